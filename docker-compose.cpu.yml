# The whole system on a machine with no GPU, as a short job that ends by itself:
#
#   export TADPOLE_TOKEN=$(openssl rand -hex 16)
#   docker compose -f docker-compose.yml -f docker-compose.cpu.yml up --build --exit-code-from learner
#
# It runs what `tadpole run` picks on a CPU: cartpole-swingup scored by the toy cartpole model
# that ships in the package (the contrastive reward "a pole pointing up" vs "a pole hanging
# down"), TD-MPC's small CPU preset `cpu-small` (not the paper's settings), 64-pixel frames in
# fast render quality, two actors. The learner exits with code 0 once it holds TADPOLE_STEPS
# env steps and has done their updates; compose then stops the rest. The run folder stays on
# the host in ./runs/TADPOLE_RUN: episodes.log, checkpoint, metrics.csv, plot.png.
#
# The images are the GPU ones, unchanged; only the commands differ. TADPOLE_SCORER=mock swaps
# the toy model for the mock scorer.
services:
  reward:
    command:
      - --scorer=${TADPOLE_SCORER:-diffusion}
      - --model=/models/toy-cartpole
      - --device=cpu
      - --variant=contrastive
      - --negative-prompt=a pole hanging down
      - --max-batch=${TADPOLE_MAX_BATCH:-64}
    environment:
      OMP_NUM_THREADS: ${TADPOLE_REWARD_THREADS:-1} # actors and learner share the cores
    volumes: !reset []
    deploy:
      replicas: 1
      resources: !reset {}
    healthcheck:
      interval: 3s
      start_period: 300s

  learner:
    command:
      - --task=cartpole-swingup
      - --prompt=a pole pointing up
      - --run-dir=/runs/${TADPOLE_RUN:-cpu-cartpole}
      - --device=cpu
      - --preset=cpu-small
      - --threads=1
      - --checkpoint-every=500
      - --set
      - train_steps=${TADPOLE_STEPS:-1500}
      - seed_steps=${TADPOLE_SEED_STEPS:-1000}
      - eval_freq=750
      - eval_episodes=1
      - --exit-when-trained
    deploy:
      resources: !reset {}
    healthcheck:
      interval: 3s

  actor:
    command:
      - --env=cartpole-swingup
      - --prompt=a pole pointing up
      - --reward-server=dns:///reward:50051
      - --learner=learner:50061
      - --num-envs=1
      - --render-size=64
      - --render-quality=fast
      - --action-repeat=8
      - --log-every-s=15
      - --eval-dir=/runs/${TADPOLE_RUN:-cpu-cartpole}/videos
    deploy:
      replicas: ${TADPOLE_ACTORS:-2}
