# The TD-MPC learner: model, replay and batched planning on a GPU. It needs torch and the
# `learn` extra only: no diffusers, no MuJoCo, no Meta-World (the task's sizes come from the
# task table, not from building the environment).
#
# The image holds the installed wheel, not the source tree. pip fetches from PyPI; for an
# offline or air-gapped build, serve a wheelhouse (`pip wheel -w DIR ...`) and pass
# `--build-arg WHEELS=URL-or-dir-of-it`: then pip installs from it alone (--no-index).
#
# Every image starts from the same Python (3.11.13): Ray refuses a cluster whose nodes run
# different Python versions, down to the patch. torch's CUDA wheels bring their own CUDA and
# cuDNN; the GPU node gives the driver (NVIDIA container toolkit or Kubernetes device plugin).
FROM python:3.11.13-slim-bookworm AS base
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1 PIP_ROOT_USER_ACTION=ignore \
    PYTHONUNBUFFERED=1 NVIDIA_DRIVER_CAPABILITIES=compute,utility
ARG WHEELS=
# torch first, in its own layer: its CUDA wheels are the big layer and change least
RUN pip install -q ${WHEELS:+--no-index --find-links $WHEELS} "torch==2.13.0"

# The project's wheel, built from the source tree in a throw-away stage.
FROM base AS wheel
ARG WHEELS=
COPY pyproject.toml setup.py README.md /src/
COPY tadpole /src/tadpole
RUN pip wheel -q --no-deps ${WHEELS:+--no-index --find-links $WHEELS} -w /dist /src

FROM base
ARG WHEELS=
COPY --from=wheel /dist /dist
# EXTRAS: the extras installed; add `ray` for a Ray cluster (deploy/kubernetes/raycluster.yaml).
# With `ray`, the image gets exactly Ray $RAY with its dashboard and job server
# (ray[default]): a RayCluster's rayVersion and every node must name the same release.
ARG EXTRAS=learn
ARG RAY=2.61.0
RUN case ",$EXTRAS," in *,ray,*) ray="ray[default]==$RAY" ;; *) ray="" ;; esac \
    && pip install -q ${WHEELS:+--no-index --find-links $WHEELS} "$(echo /dist/*.whl)[$EXTRAS]" $ray \
    && rm -rf /dist \
    && python -c 'import tadpole.learner.process' && tadpole learn --help >/dev/null
WORKDIR /work
EXPOSE 50061
HEALTHCHECK --interval=10s --timeout=5s --start-period=120s --retries=3 \
    CMD python -c "import grpc; from tadpole.health import wait_serving; wait_serving(grpc.insecure_channel('127.0.0.1:50061'), 'tadpole.v1.LearnerService', 4)"
ENTRYPOINT ["tadpole", "learn", "--host", "0.0.0.0", "--port", "50061"]
