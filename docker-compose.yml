# A full TADPoLe run on one GPU machine: `docker compose up` (see README "Docker").
#   reward  : the diffusion reward server(s); TADPOLE_REWARD_REPLICAS of them, reached by the
#             actors through gRPC round-robin over the service's DNS name
#   learner : TD-MPC, batched planning for every actor; run folder in ./runs
#   actor   : MuJoCo actors on the CPU; `docker compose up --scale actor=8`
# Settings come from the environment or an .env file beside this one (TADPOLE_* below).
# TADPOLE_TOKEN is required: the reward server's bearer token (any printable ASCII without
# spaces, e.g. `openssl rand -hex 16`); the actors send it. No token, no start: compose never
# runs an open reward server.
# Builds fetch from PyPI; TADPOLE_WHEELS=URL-or-dir of a wheelhouse builds offline from it alone.
# No GPU: `docker compose -f docker-compose.yml -f docker-compose.cpu.yml up --build
# --exit-code-from learner` runs a short complete job on the CPU (see that file).
name: tadpole

x-build-args: &build-args
  WHEELS: ${TADPOLE_WHEELS:-}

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
      args: *build-args
    image: tadpole-server:latest
    command:
      - --scorer=${TADPOLE_SCORER:-diffusion}
      - --model=${TADPOLE_MODEL:-stabilityai/stable-diffusion-2-1-base}
      - --max-batch=${TADPOLE_MAX_BATCH:-64}
    environment:
      TADPOLE_TOKEN: ${TADPOLE_TOKEN:?set TADPOLE_TOKEN, the reward server's bearer token}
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
      args: *build-args
    image: tadpole-learner:latest
    command:
      - --task=${TADPOLE_TASK:-humanoid-stand}
      - --prompt=${TADPOLE_PROMPT:-a person standing}
      - --run-dir=/runs/${TADPOLE_RUN:-humanoid-stand}
      - --device=cuda
    environment:
      # LearnerService needs the same bearer token (the actors send it; health stays open)
      TADPOLE_TOKEN: ${TADPOLE_TOKEN:?set TADPOLE_TOKEN, the reward server's bearer token}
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
      args: *build-args
    image: tadpole-actor:latest
    command:
      - --env=${TADPOLE_TASK:-humanoid-stand}
      - --prompt=${TADPOLE_PROMPT:-a person standing}
      - --reward-server=dns:///reward:50051
      - --learner=learner:50061
      - --num-envs=${TADPOLE_ENVS_PER_ACTOR:-4}
      - --eval-dir=/runs/${TADPOLE_RUN:-humanoid-stand}/videos
      # TADPOLE_SKY=/path/to/skybox.png: that sky in the Humanoid and Dog scenes (unset: procedural)
      - --sky=${TADPOLE_SKY:+/tadpole/sky.png}
    environment:
      TADPOLE_TOKEN: ${TADPOLE_TOKEN:?set TADPOLE_TOKEN, the reward server's bearer token}
    volumes:
      - ./runs:/runs
      - ${TADPOLE_SKY:-/dev/null}:/tadpole/sky.png:ro
    depends_on:
      reward:
        condition: service_healthy
      learner:
        condition: service_healthy
    deploy:
      replicas: ${TADPOLE_ACTORS:-2}
    restart: on-failure
