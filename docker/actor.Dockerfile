# An actor: MuJoCo environments rendered headless (EGL with Mesa, or OSMesa), no GPU, no torch.
#
# The image holds the installed wheel and its `sim` extra, not the source tree. pip fetches
# from PyPI; for an offline or air-gapped build, serve a wheelhouse (`pip wheel -w DIR ...`)
# and pass `--build-arg WHEELS=URL-or-dir-of-it`: then pip installs from it alone (--no-index).
#
# Every image starts from the same Python (3.11.13): Ray refuses a cluster whose nodes run
# different Python versions, down to the patch.
FROM python:3.11.13-slim-bookworm AS base
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1 PIP_ROOT_USER_ACTION=ignore \
    PYTHONUNBUFFERED=1

# The project's wheel, built from the source tree in a throw-away stage.
FROM base AS wheel
ARG WHEELS=
COPY pyproject.toml setup.py README.md /src/
COPY tadpole /src/tadpole
RUN pip wheel -q --no-deps ${WHEELS:+--no-index --find-links $WHEELS} -w /dist /src

FROM base
ARG WHEELS=
ENV DEBIAN_FRONTEND=noninteractive MUJOCO_GL=egl
RUN apt-get update -qq && apt-get install -y -qq --no-install-recommends \
        libegl1 libgl1-mesa-dri libosmesa6 libglib2.0-0 \
    && rm -rf /var/lib/apt/lists/*
COPY --from=wheel /dist /dist
# EXTRAS: the extras installed; add `ray` for a Ray cluster (deploy/kubernetes/raycluster.yaml).
# With `ray`, the image gets exactly Ray $RAY with its dashboard and job server
# (ray[default]): a RayCluster's rayVersion and every node must name the same release.
ARG EXTRAS=sim
ARG RAY=2.61.0
RUN case ",$EXTRAS," in *,ray,*) ray="ray[default]==$RAY" ;; *) ray="" ;; esac \
    && pip install -q ${WHEELS:+--no-index --find-links $WHEELS} "$(echo /dist/*.whl)[$EXTRAS]" $ray \
    && rm -rf /dist \
    && python -c 'import tadpole.actor.process, mujoco, dm_control' && tadpole actor --help >/dev/null
WORKDIR /work
# The actor id must be unique per process: the container's hostname plus its start time.
# TADPOLE_TOKEN, when set, is the reward server's bearer token.
ENTRYPOINT ["sh", "-c", "exec tadpole actor --actor-id \"$(hostname)-$(date +%s)\" \"$@\"", "actor"]
