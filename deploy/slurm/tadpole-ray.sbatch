#!/bin/bash
# The TADPoLe job on a Slurm allocation: Ray on every allocated node, then `tadpole run --ray`.
#
#   sbatch deploy/slurm/tadpole-ray.sbatch                       # defaults below
#   TASK=humanoid-stand PROMPT="a person standing" ACTORS=16 sbatch deploy/slurm/tadpole-ray.sbatch
#
# The first node is the GPU node: it runs the Ray head, the reward replica(s) and the learner
# (custom resource gpu_node). Every other node runs actors (custom resource cpu_node). The run
# folder must be on a file system the first node can reach (the learner writes it there);
# $RUN_DIR defaults to the submission directory, usually a shared home or scratch.
#
#SBATCH --job-name=tadpole
#SBATCH --nodes=3
#SBATCH --ntasks-per-node=1
#SBATCH --cpus-per-task=16
#SBATCH --gpus-per-node=1
#SBATCH --time=24:00:00
#SBATCH --output=tadpole-%j.out

set -euo pipefail

TASK=${TASK:-humanoid-stand}
PROMPT=${PROMPT:-a person standing}
ACTORS=${ACTORS:-8}
ENVS_PER_ACTOR=${ENVS_PER_ACTOR:-4}
REWARD_REPLICAS=${REWARD_REPLICAS:-1}
STEPS=${STEPS:-2000000}
RUN_DIR=${RUN_DIR:-$SLURM_SUBMIT_DIR/runs/$TASK-$SLURM_JOB_ID}
RAY_PORT=${RAY_PORT:-6379}
# export TADPOLE_TOKEN=...   # every reward server and client then uses this bearer token

# Ray >= 2.61 authenticates every connection with one token: the same one on every node
# (srun passes the environment on)
export RAY_AUTH_MODE=token
RAY_AUTH_TOKEN=${RAY_AUTH_TOKEN:-$(python3 -c 'import secrets; print(secrets.token_hex(16))')}
export RAY_AUTH_TOKEN

mapfile -t nodes < <(scontrol show hostnames "$SLURM_JOB_NODELIST")
head_node=${nodes[0]}
head_ip=$(srun --nodes=1 --ntasks=1 -w "$head_node" hostname --ip-address | awk '{print $1}')
address="$head_ip:$RAY_PORT"
echo "tadpole: Ray head on $head_node ($address); ${#nodes[@]} nodes"

srun --nodes=1 --ntasks=1 -w "$head_node" \
    ray start --head --node-ip-address="$head_ip" --port="$RAY_PORT" \
    --num-cpus="$SLURM_CPUS_PER_TASK" --num-gpus=1 --resources='{"gpu_node": 4}' \
    --include-dashboard=false --disable-usage-stats --block &

# The workers join once the head answers.
until ray health-check --address "$address" >/dev/null 2>&1; do sleep 2; done
for node in "${nodes[@]:1}"; do
    srun --nodes=1 --ntasks=1 -w "$node" \
        ray start --address="$address" --num-cpus="$SLURM_CPUS_PER_TASK" \
        --resources="{\"cpu_node\": $SLURM_CPUS_PER_TASK}" --disable-usage-stats --block &
done

mkdir -p "$RUN_DIR"
status=0
tadpole run --ray "$address" --task "$TASK" --prompt "$PROMPT" --steps "$STEPS" \
    --actors "$ACTORS" --envs-per-actor "$ENVS_PER_ACTOR" --reward-replicas "$REWARD_REPLICAS" \
    --run-dir "$RUN_DIR" --no-progress \
    --resources reward:GPU=0.5,gpu_node=1 learner:GPU=0.5,gpu_node=1 actor:CPU=2,cpu_node=2 || status=$?

ray stop || true
exit "$status"
