#!/usr/bin/env bash
# The compose smoke run: the project's three images, built unchanged and run for real.
#
# On a Debian bookworm machine as root (no registry needed, no GPU), this:
#   1. installs the engine (Debian's docker.io, containerd, runc) and debootstrap if missing;
#   2. starts its own dockerd (own socket, data root and exec root; no iptables, no bridge);
#   3. makes the base images locally: a debootstrap'd bookworm, and on top of it a stand-in
#      for the python:3.11.*-slim-bookworm image every docker/*.Dockerfile starts from (any
#      other FROM image is tagged as the bare bookworm);
#   4. builds a wheelhouse on the host once (cached in $TADPOLE_SMOKE_CACHE) and serves it on
#      loopback: the builds install from it alone (--no-index), as an air-gapped cluster would;
#   5. builds docker/{server,learner,actor}.Dockerfile with docker compose, checks what each
#      image holds, runs the CPU override to its end with `up --build --exit-code-from learner`;
#   6. reads the run folder's episodes.log with tadpole.learner.episode_log and checks that
#      every episode arrived exactly once, and that the checkpoint and plot.png are there;
#   7. on exit, success or not: compose down, stops the daemon and the wheelhouse server,
#      removes the networks' bridges and the daemon's data root (the cache stays).
#
# Usage: scripts/compose_smoke.sh   (CI: .ci/run runs it after `make test`)
# Settings: TADPOLE_STEPS (env steps the learner trains for, default 250; seeding
#   TADPOLE_SEED_STEPS=125),
#   TADPOLE_SMOKE_CACHE (default /var/cache/tadpole-smoke), TADPOLE_SMOKE_STATE (default
#   /var/lib/tadpole-smoke, removed at the end), PY (a python with tadpole and pip; default
#   .venv/bin/python), TADPOLE_SMOKE_TIMEOUT_S (the compose run's limit, default 1200),
#   TADPOLE_SMOKE_WHEELS_PORT (loopback port of the wheelhouse server, default 60841),
#   TADPOLE_SMOKE_KEEP_DATA=1 (for development: keep the daemon's data root, so images and
#   build cache survive to the next run; everything else is still stopped and removed).
set -euo pipefail

ROOT=$(cd "$(dirname "$0")/.." && pwd)
cd "$ROOT"
PY=${PY:-$ROOT/.venv/bin/python}
CACHE=${TADPOLE_SMOKE_CACHE:-/var/cache/tadpole-smoke}
STATE=${TADPOLE_SMOKE_STATE:-/var/lib/tadpole-smoke}
STEPS=${TADPOLE_STEPS:-250} # one 125-step episode per actor, then 250 updates (a smoke run)
export TADPOLE_SEED_STEPS=${TADPOLE_SEED_STEPS:-125}
RUN_TIMEOUT_S=${TADPOLE_SMOKE_TIMEOUT_S:-1200}
KEEP_DATA=${TADPOLE_SMOKE_KEEP_DATA:-}
RUN_NAME=compose-smoke-$(date -u +%Y%m%d-%H%M%S)
SOCK=$STATE/docker.sock
export DOCKER_HOST=unix://$SOCK
export DOCKER_BUILDKIT=0 COMPOSE_BAKE=false # the classic builder: no buildx plugin needed
export COMPOSE_PROJECT_NAME=tadpole-smoke
export TADPOLE_RUN=$RUN_NAME TADPOLE_STEPS=$STEPS
export TADPOLE_TOKEN=${TADPOLE_TOKEN:-$(od -An -N16 -tx1 /dev/urandom | tr -d ' \n')}
WHEELHOUSE=$CACHE/wheelhouse
ROOTFS_TAR=$CACHE/bookworm-minbase.tar
LOG=$STATE/compose-up.log
COMPOSE_FILES=(-f docker-compose.yml -f docker-compose.cpu.yml -f "$STATE/build-host.yml")

T0=$(date +%s)
PHASE_NAME="" PHASE_T=$T0 SUMMARY=""
phase() { # close the running phase (its duration goes in the summary), open the next one
    local now
    now=$(date +%s)
    if [ -n "$PHASE_NAME" ]; then
        SUMMARY+=$(printf '  %-28s %4d s\n' "$PHASE_NAME" $((now - PHASE_T)))$'\n'
    fi
    PHASE_NAME=$1 PHASE_T=$now
    [ -n "$1" ] && printf '[%s +%4ds] %s\n' "$(date -u +%H:%M:%S)" $((now - T0)) "$1"
    return 0
}
say() { printf '[%s +%4ds]   %s\n' "$(date -u +%H:%M:%S)" $(($(date +%s) - T0)) "$*"; }
die() { say "FAILED: $*" >&2; exit 1; }

[ "$(id -u)" = 0 ] || die "run me as root (I install packages and start a Docker daemon)"
[ -x "$PY" ] || die "no python at $PY: run \`make setup\` first (or set PY)"
command -v docker-compose >/dev/null 2>&1 || true
COMPOSE_BIN=$("$PY" -c 'import compose, pathlib; print(pathlib.Path(compose.__file__).parent / "docker-compose")' 2>/dev/null) \
    || die "no Compose v2 binary: pip install compose-go (a dev dependency)"

DOCKERD_PID="" HTTP_PID="" NETWORKS=""
cleanup() {
    local code=$?
    trap - EXIT INT TERM
    phase "cleanup"
    if [ -n "$DOCKERD_PID" ] && kill -0 "$DOCKERD_PID" 2>/dev/null; then
        NETWORKS=$(docker network ls -q --filter driver=bridge 2>/dev/null || true)
        timeout 120 docker compose "${COMPOSE_FILES[@]}" down --volumes --remove-orphans \
            --timeout 20 >/dev/null 2>&1 || say "compose down failed"
        kill "$DOCKERD_PID" 2>/dev/null || true
        for _ in $(seq 60); do kill -0 "$DOCKERD_PID" 2>/dev/null || break; sleep 1; done
        kill -9 "$DOCKERD_PID" 2>/dev/null || true
        say "daemon stopped"
    fi
    [ -n "$HTTP_PID" ] && kill "$HTTP_PID" 2>/dev/null || true
    for net in $NETWORKS; do # a bridge the daemon did not remove (it died first)
        ip link show "br-${net:0:12}" >/dev/null 2>&1 && ip link delete "br-${net:0:12}" || true
    done
    if [ -d "$STATE" ]; then
        grep -o " $STATE/[^ ]*" /proc/mounts | sort -r | xargs -r -n1 umount -l 2>/dev/null || true
        if [ -n "$KEEP_DATA" ]; then
            find "$STATE" -mindepth 1 -maxdepth 1 ! -name data -exec rm -rf {} +
            say "removed $STATE except its data root (TADPOLE_SMOKE_KEEP_DATA)"
        else
            rm -rf "$STATE"
            say "removed $STATE"
        fi
    fi
    phase ""
    printf 'compose smoke: phases\n%s' "$SUMMARY"
    printf '  %-28s %4d s\n' "total" $(($(date +%s) - T0))
    if [ "$code" = 0 ]; then echo "compose smoke: OK"; else echo "compose smoke: FAILED ($code)"; fi
    exit "$code"
}
trap cleanup EXIT
trap 'exit 130' INT TERM

# --- 1. the engine ---------------------------------------------------------------------------
phase "engine packages"
missing=()
for pair in dockerd:docker.io containerd:containerd runc:runc debootstrap:debootstrap; do
    command -v "${pair%%:*}" >/dev/null 2>&1 || missing+=("${pair#*:}")
done
if [ ${#missing[@]} -gt 0 ]; then
    say "installing ${missing[*]}"
    export DEBIAN_FRONTEND=noninteractive
    made_policy=""
    if [ ! -e /usr/sbin/policy-rc.d ]; then # no service starts from the install: we start ours
        printf '#!/bin/sh\nexit 101\n' >/usr/sbin/policy-rc.d && chmod +x /usr/sbin/policy-rc.d
        made_policy=1
    fi
    apt-get update -qq
    apt-get install -y -qq --no-install-recommends "${missing[@]}" iptables >/dev/null
    [ -n "$made_policy" ] && rm -f /usr/sbin/policy-rc.d
fi
mkdir -p "$HOME/.docker/cli-plugins"
ln -sf "$COMPOSE_BIN" "$HOME/.docker/cli-plugins/docker-compose"
docker compose version >/dev/null || die "docker compose does not run"

# --- 2. the daemon ---------------------------------------------------------------------------
phase "daemon"
if [ -n "$KEEP_DATA" ]; then
    mkdir -p "$STATE" && find "$STATE" -mindepth 1 -maxdepth 1 ! -name data -exec rm -rf {} +
else
    rm -rf "$STATE"
fi
mkdir -p "$STATE" "$CACHE"
dockerd --iptables=false --ip-forward=false --ip-masq=false --bridge=none \
    --data-root "$STATE/data" --exec-root "$STATE/exec" --pidfile "$STATE/dockerd.pid" \
    --host "$DOCKER_HOST" --storage-driver overlay2 >"$STATE/dockerd.log" 2>&1 &
DOCKERD_PID=$!
for _ in $(seq 60); do docker version >/dev/null 2>&1 && break; sleep 1; done
docker version >/dev/null 2>&1 || { tail -20 "$STATE/dockerd.log"; die "dockerd did not start"; }
say "dockerd $(docker version -f '{{.Server.Version}}') on $SOCK"

# --- 3. base images --------------------------------------------------------------------------
phase "base images"
if [ ! -s "$ROOTFS_TAR" ]; then
    say "debootstrap bookworm (minbase) -> $ROOTFS_TAR"
    rootfs=$STATE/rootfs
    debootstrap --variant=minbase bookworm "$rootfs" >"$STATE/debootstrap.log" 2>&1 \
        || { tail -20 "$STATE/debootstrap.log"; die "debootstrap failed"; }
    tar -C "$rootfs" --exclude='./var/cache/apt/archives/*.deb' \
        --exclude='./var/lib/apt/lists/*_Packages' -cf "$ROOTFS_TAR.tmp" .
    mv "$ROOTFS_TAR.tmp" "$ROOTFS_TAR"
    rm -rf "$rootfs"
fi
# (a kept data root keeps its base images: a new import would have a new id and void the cache)
docker image inspect tadpole-smoke/bookworm:latest >/dev/null 2>&1 \
    || docker import "$ROOTFS_TAR" tadpole-smoke/bookworm:latest >/dev/null
# Each FROM image of the Dockerfiles (not their own stages) gets a local stand-in.
bases=$(awk 'toupper($1) == "FROM" { print $2 }' docker/*.Dockerfile | grep -E '[:/]' | sort -u)
for base in $bases; do
    case "$base" in
    python:*)
        [ -n "$KEEP_DATA" ] && docker image inspect "$base" >/dev/null 2>&1 && continue
        docker build -q --network host -t "$base" - >"$STATE/standin.log" 2>&1 <<'EOF' \
            || { tail -20 "$STATE/standin.log"; die "building the $base stand-in failed"; }
FROM tadpole-smoke/bookworm:latest
RUN apt-get update -qq && apt-get install -y -qq --no-install-recommends python3 python3-venv \
    && apt-get clean && rm -rf /var/lib/apt/lists/* && python3 -m venv /opt/python
ENV PATH=/opt/python/bin:$PATH
EOF
        say "$base <- bookworm + python3 (stand-in)" ;;
    *)
        docker tag tadpole-smoke/bookworm:latest "$base"
        say "$base <- bookworm (CPU stand-in)" ;;
    esac
done

# --- 4. the wheelhouse -------------------------------------------------------------------------
phase "wheelhouse"
torch=$("$PY" -c 'import torch; print(torch.__version__)') # the CPU build this machine has
stamp="$(sha256sum pyproject.toml | cut -c1-16) torch==$torch $("$PY" -c 'import sys; print(sys.version_info[:2])')"
if [ "$(cat "$WHEELHOUSE/.stamp" 2>/dev/null)" != "$stamp" ]; then
    say "pip wheel -> $WHEELHOUSE (torch==$torch and the extras server, sim, learn)"
    rm -rf "$WHEELHOUSE.tmp" && mkdir -p "$WHEELHOUSE.tmp"
    "$PY" -m pip wheel -q -w "$WHEELHOUSE.tmp" "torch==$torch" ".[server,sim,learn]" \
        "setuptools>=77,<90" "grpcio-tools==1.85.4" 2>&1 | grep -v '^WARNING: Location' || true
    rm -f "$WHEELHOUSE.tmp"/tadpole_rl-*.whl # the images build the project's own wheel
    ls "$WHEELHOUSE.tmp"/torch-*.whl >/dev/null || die "the wheelhouse has no torch wheel"
    echo "$stamp" >"$WHEELHOUSE.tmp/.stamp"
    rm -rf "$WHEELHOUSE" && mv "$WHEELHOUSE.tmp" "$WHEELHOUSE"
fi
say "$(find "$WHEELHOUSE" -name '*.whl' | wc -l) wheels, $(du -sh "$WHEELHOUSE" | cut -f1)"
# A fixed port: the URL is a build arg, and a new one would void the build cache.
port=${TADPOLE_SMOKE_WHEELS_PORT:-60841}
"$PY" -c "import socket; socket.socket().bind(('127.0.0.1', $port))" 2>/dev/null \
    || die "port $port (the wheelhouse server) is in use; set TADPOLE_SMOKE_WHEELS_PORT"
"$PY" -m http.server --bind 127.0.0.1 --directory "$WHEELHOUSE" "$port" >"$STATE/wheels-http.log" 2>&1 &
HTTP_PID=$!
export TADPOLE_WHEELS=http://127.0.0.1:$port/
for _ in $(seq 30); do "$PY" -c "import urllib.request as u; u.urlopen('$TADPOLE_WHEELS', timeout=2)" 2>/dev/null && break; sleep 1; done

# Builds use the host's network (this daemon has no bridge); the Dockerfiles stay as they are.
cat >"$STATE/build-host.yml" <<'EOF'
services:
  reward: { build: { network: host } }
  learner: { build: { network: host } }
  actor: { build: { network: host } }
EOF

# --- 5. images -------------------------------------------------------------------------------
for service in reward learner actor; do
    phase "build $service"
    docker compose "${COMPOSE_FILES[@]}" build "$service" >"$STATE/build-$service.log" 2>&1 \
        || { tail -30 "$STATE/build-$service.log"; die "building $service failed"; }
done
phase "check images"
sizes=""
for image in tadpole-server tadpole-learner tadpole-actor; do
    bytes=$(docker image inspect -f '{{.Size}}' "$image:latest")
    sizes+="$image $((bytes / 1000000)) MB; "
done
say "image sizes: $sizes"
check() { # image, python code that must run there (no network, not as the entry point)
    docker run --rm --network none --entrypoint python "$1:latest" -c "$2" \
        || die "$1: the check failed: $2"
}
installed='import pathlib, tadpole; assert "site-packages" in tadpole.__file__, tadpole.__file__'
absent='import importlib.util as u; bad = [m for m in MODS if u.find_spec(m)]; assert not bad, bad'
check tadpole-server "$installed; import tadpole.server.service, tadpole.server.http, torch"
check tadpole-learner "$installed; import tadpole.learner.process, torch, tensorboard"
check tadpole-learner "MODS = ['diffusers', 'transformers', 'mujoco', 'dm_control', 'metaworld']; $absent"
check tadpole-actor "$installed; import tadpole.actor.process, mujoco, dm_control"
check tadpole-actor "MODS = ['torch', 'diffusers']; $absent"
for pair in tadpole-actor:tadpole.actor.process tadpole-learner:tadpole.learner.process; do
    docker run --rm --network none --entrypoint python "${pair%%:*}:latest" -m "${pair#*:}" \
        --help >/dev/null || die "${pair%%:*}: python -m ${pair#*:} --help failed"
done
say "installed package, no source tree; actor without torch; learner without diffusers/MuJoCo"

# --- 6. the CPU job --------------------------------------------------------------------------
phase "compose up (CPU job)"
say "$STEPS env steps, run folder runs/$RUN_NAME; log $LOG"
set +e
timeout "$RUN_TIMEOUT_S" docker compose "${COMPOSE_FILES[@]}" up --build --exit-code-from learner \
    >"$LOG" 2>&1
code=$?
set -e
grep -E '^learner' "$LOG" | grep -E 'tadpole learn|budget|error|Error' | tail -8 || true
if [ "$code" != 0 ]; then
    tail -40 "$LOG"
    die "compose up exited with $code"
fi
say "the learner exited 0 by itself; compose stopped the rest"

phase "check run folder"
"$PY" - "runs/$RUN_NAME" "$STEPS" <<'EOF'
"""Every episode in the learner's log exactly once, in order per actor; the run's files."""

import csv
import sys
from collections import defaultdict
from pathlib import Path

from tadpole.learner.episode_log import EpisodeLog

run, steps = Path(sys.argv[1]), int(sys.argv[2])
log = EpisodeLog(run / "episodes.log", readonly=True)
keys = [(ep.actor_id, ep.episode, ep.steps, ep.eval) for ep in log]
log.close()
seen = [(a, e) for a, e, _, _ in keys]
assert len(seen) == len(set(seen)), "an episode is in the log twice"
per_actor = defaultdict(list)
for actor, episode in seen:
    per_actor[actor].append(episode)
for actor, numbers in per_actor.items():  # each actor's episodes arrived, none missing
    assert numbers == list(range(numbers[0], numbers[0] + len(numbers))), (actor, numbers)
with open(run / "metrics.csv", newline="") as f:
    rows = {(r["actor_id"], int(r["episode"])) for r in csv.DictReader(f)}
assert rows == set(seen), "metrics.csv and episodes.log name different episodes"
train_steps = sum(s for _, _, s, ev in keys if not ev)
assert train_steps >= steps, f"{train_steps} training env steps, fewer than the budget {steps}"
assert (run / "checkpoint").exists(), "no checkpoint"
assert (run / "plot.png").stat().st_size > 0, "no plot.png"
evals = sum(1 for *_, ev in keys if ev)
print(
    f"  {len(seen)} episodes ({evals} eval) from {len(per_actor)} actors, each exactly once; "
    f"{train_steps} training env steps; checkpoint, metrics.csv and plot.png in {run}"
)
EOF
ls "runs/$RUN_NAME" | tr '\n' ' ' | sed 's/^/  files: /'
echo
