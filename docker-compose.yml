# A full TADPoLe run on one GPU machine: `docker compose up` (see README "Docker").
#   reward  : the diffusion reward server(s); TADPOLE_REWARD_REPLICAS of them, reached by the
#             actors through gRPC round-robin over the service's DNS name
#   learner : TD-MPC, batched planning for every actor; run folder in ./runs
#   actor   : MuJoCo actors on the CPU; `docker compose up --scale actor=8`
# Settings come from the environment or an .env file beside this one (TADPOLE_* below).
name: tadpole

x-gpu: &gpu
  resources:
    reservations:
      devices:
        - driver: nvidia
          count: 1
          capabilities: [gpu]

services:
  reward:
    build:
      context: .
      dockerfile: docker/server.Dockerfile
    image: tadpole-server:latest
    command:
      - --scorer=${TADPOLE_SCORER:-diffusion}
      - --model=${TADPOLE_MODEL:-stabilityai/stable-diffusion-2-1-base}
      - --max-batch=${TADPOLE_MAX_BATCH:-64}
    environment:
      TADPOLE_TOKEN: ${TADPOLE_TOKEN:-}
    volumes:
      - ${HF_CACHE:-~/.cache/huggingface}:/hf:ro
    deploy:
      replicas: ${TADPOLE_REWARD_REPLICAS:-1}
      <<: *gpu
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=4)"]
      interval: 10s
      timeout: 5s
      retries: 3
      start_period: 600s

  learner:
    build:
      context: .
      dockerfile: docker/learner.Dockerfile
    image: tadpole-learner:latest
    command:
      - --task=${TADPOLE_TASK:-humanoid-stand}
      - --prompt=${TADPOLE_PROMPT:-a person standing}
      - --run-dir=/runs/${TADPOLE_RUN:-humanoid-stand}
      - --device=cuda
      - --eval-every=${TADPOLE_EVAL_EVERY:-20}
    volumes:
      - ./runs:/runs
    deploy:
      <<: *gpu
    healthcheck:
      test: ["CMD", "python", "-c", "import grpc; from tadpole.health import wait_serving; wait_serving(grpc.insecure_channel('127.0.0.1:50061'), 'tadpole.v1.LearnerService', 4)"]
      interval: 10s
      timeout: 5s
      retries: 3
      start_period: 120s

  actor:
    build:
      context: .
      dockerfile: docker/actor.Dockerfile
    image: tadpole-actor:latest
    command:
      - --env=${TADPOLE_TASK:-humanoid-stand}
      - --prompt=${TADPOLE_PROMPT:-a person standing}
      - --reward-server=dns:///reward:50051
      - --learner=learner:50061
      - --num-envs=${TADPOLE_ENVS_PER_ACTOR:-4}
      - --eval-dir=/runs/${TADPOLE_RUN:-humanoid-stand}/videos
    volumes:
      - ./runs:/runs
    depends_on:
      reward:
        condition: service_healthy
      learner:
        condition: service_healthy
    deploy:
      replicas: ${TADPOLE_ACTORS:-2}
    restart: on-failure
