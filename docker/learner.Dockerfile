# The TD-MPC learner: model, replay and batched planning on a GPU; MuJoCo only to read the
# task's observation and action sizes.
FROM nvidia/cuda:12.8.1-cudnn-runtime-ubuntu24.04
ENV DEBIAN_FRONTEND=noninteractive PIP_NO_CACHE_DIR=1 PYTHONUNBUFFERED=1 MUJOCO_GL=egl
RUN apt-get update -qq && apt-get install -y -qq --no-install-recommends \
        python3 python3-venv python3-dev build-essential libegl1 libgl1-mesa-dri libosmesa6 \
    && rm -rf /var/lib/apt/lists/* \
    && python3 -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH
WORKDIR /src
RUN pip install -q "torch==2.13.0"
COPY pyproject.toml setup.py README.md ./
COPY tadpole tadpole
COPY server server
COPY actor actor
COPY learner learner
COPY protos protos
COPY benchmarks benchmarks
COPY toy toy
RUN pip install -q ".[server,sim]"
EXPOSE 50061
HEALTHCHECK --interval=10s --timeout=5s --start-period=120s --retries=3 \
    CMD python -c "import grpc; from tadpole.health import wait_serving; wait_serving(grpc.insecure_channel('127.0.0.1:50061'), 'tadpole.v1.LearnerService', 4)"
ENTRYPOINT ["python", "-m", "tadpole.learner.process", "--host", "0.0.0.0", "--port", "50061"]
