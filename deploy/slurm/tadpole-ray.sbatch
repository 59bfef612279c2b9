#!/bin/bash
# The TADPoLe job on a Slurm allocation: Ray on every allocated node, then `tadpole run --ray`.
#
#   sbatch deploy/slurm/tadpole-ray.sbatch                       # defaults below
#   TASK=humanoid-stand PROMPT="a person standing" ACTORS=16 sbatch deploy/slurm/tadpole-ray.sbatch
#
# A heterogeneous job of two components. Component 0 is one GPU node: the Ray head, the reward
# replica(s) and the learner (custom resource gpu_node); the GPU is split between them
# (REWARD_REPLICAS replicas and the learner get an equal share each). Component 1 is the actor
# nodes (custom resource cpu_node): no GPU is reserved there. Change the node count of the
# second `--nodes` for more actor nodes. The run folder must be on a file system every node
# can reach (the learner writes it, the actors their logs and evaluation videos); $RUN_DIR
# defaults to the submission directory, usually a shared home or scratch.
#
# The script waits at most HEAD_TIMEOUT_S for the head to answer and JOIN_TIMEOUT_S for every
# actor node to join, and ends with a one-line reason otherwise (no allocation burnt waiting).
#
#SBATCH --job-name=tadpole
#SBATCH --time=24:00:00
#SBATCH --output=tadpole-%j.out
#SBATCH --nodes=1
#SBATCH --ntasks-per-node=1
#SBATCH --cpus-per-task=16
#SBATCH --gpus-per-node=1
#SBATCH hetjob
#SBATCH --nodes=2
#SBATCH --ntasks-per-node=1
#SBATCH --cpus-per-task=16

set -euo pipefail

TASK=${TASK:-humanoid-stand}
PROMPT=${PROMPT:-a person standing}
ACTORS=${ACTORS:-8}
ENVS_PER_ACTOR=${ENVS_PER_ACTOR:-4}
REWARD_REPLICAS=${REWARD_REPLICAS:-1}
STEPS=${STEPS:-2000000}
RUN_DIR=${RUN_DIR:-$SLURM_SUBMIT_DIR/runs/$TASK-$SLURM_JOB_ID}
RAY_PORT=${RAY_PORT:-6379}
HEAD_TIMEOUT_S=${HEAD_TIMEOUT_S:-300}
JOIN_TIMEOUT_S=${JOIN_TIMEOUT_S:-300}
# export TADPOLE_TOKEN=...   # every reward server and client then uses this bearer token

# Ray >= 2.61 authenticates every connection with one token: the same one on every node
# (srun passes the environment on)
export RAY_AUTH_MODE=token
RAY_AUTH_TOKEN=${RAY_AUTH_TOKEN:-$(python3 -c 'import secrets; print(secrets.token_hex(16))')}
export RAY_AUTH_TOKEN

gpu_cpus=${SLURM_CPUS_PER_TASK_HET_GROUP_0:-16}
actor_cpus=${SLURM_CPUS_PER_TASK_HET_GROUP_1:-16}
head_node=$(scontrol show hostnames "$SLURM_JOB_NODELIST_HET_GROUP_0" | head -n 1)
mapfile -t actor_nodes < <(scontrol show hostnames "$SLURM_JOB_NODELIST_HET_GROUP_1")
head_ip=$(srun --het-group=0 --nodes=1 --ntasks=1 -w "$head_node" hostname --ip-address | awk '{print $1}')
address="$head_ip:$RAY_PORT"
want=$((1 + ${#actor_nodes[@]}))
# one GPU shared equally by the replicas and the learner (Ray refuses a sum above 1)
share=$(awk -v r="$REWARD_REPLICAS" 'BEGIN { printf "%g", int(10000 / (r + 1)) / 10000 }')
echo "tadpole: Ray head on $head_node ($address); ${#actor_nodes[@]} actor nodes"

steps=() # the srun steps this script started: the only Ray it stops
# shellcheck disable=SC2329 # run by the EXIT trap
stop_ray() {
    for pid in "${steps[@]}"; do kill "$pid" 2>/dev/null || true; done
    for pid in "${steps[@]}"; do wait "$pid" 2>/dev/null || true; done
}
trap stop_ray EXIT
fail() {
    echo "tadpole: $*" >&2
    exit 1
}

srun --het-group=0 --nodes=1 --ntasks=1 -w "$head_node" \
    ray start --head --node-ip-address="$head_ip" --port="$RAY_PORT" \
    --num-cpus="$gpu_cpus" --num-gpus=1 --resources="{\"gpu_node\": $((REWARD_REPLICAS + 1))}" \
    --include-dashboard=false --disable-usage-stats --block &
steps+=("$!")

# The workers join once the head answers.
deadline=$((SECONDS + HEAD_TIMEOUT_S))
until ray health-check --address "$address" >/dev/null 2>&1; do
    kill -0 "${steps[0]}" 2>/dev/null || fail "the Ray head on $head_node exited; see $SLURM_SUBMIT_DIR/tadpole-$SLURM_JOB_ID.out"
    [ "$SECONDS" -lt "$deadline" ] || fail "the Ray head on $head_node did not answer within ${HEAD_TIMEOUT_S} s (HEAD_TIMEOUT_S)"
    sleep 2
done
for node in "${actor_nodes[@]}"; do
    srun --het-group=1 --nodes=1 --ntasks=1 -w "$node" \
        ray start --address="$address" --num-cpus="$actor_cpus" \
        --resources="{\"cpu_node\": $actor_cpus}" --disable-usage-stats --block &
    steps+=("$!")
done

# Every node joined, or a one-line reason.
alive_nodes() {
    python3 - "$address" <<'EOF'
import sys

import ray

ray.init(address=sys.argv[1], log_to_driver=False, logging_level="ERROR")
print(sum(1 for node in ray.nodes() if node["Alive"]))
EOF
}
deadline=$((SECONDS + JOIN_TIMEOUT_S))
while alive=$(alive_nodes 2>/dev/null) && [ "${alive:-0}" -lt "$want" ]; do
    [ "$SECONDS" -lt "$deadline" ] || fail "only $alive of $want Ray nodes joined within ${JOIN_TIMEOUT_S} s (JOIN_TIMEOUT_S)"
    sleep 5
done
[ "${alive:-0}" -ge "$want" ] || fail "could not count the Ray nodes at $address"
echo "tadpole: $alive Ray nodes up"

mkdir -p "$RUN_DIR"
status=0
tadpole run --ray "$address" --task "$TASK" --prompt "$PROMPT" --steps "$STEPS" \
    --actors "$ACTORS" --envs-per-actor "$ENVS_PER_ACTOR" --reward-replicas "$REWARD_REPLICAS" \
    --run-dir "$RUN_DIR" --no-progress \
    --resources "reward:GPU=$share,gpu_node=1" "learner:GPU=$share,gpu_node=1" actor:CPU=2,cpu_node=2 || status=$?

exit "$status"
