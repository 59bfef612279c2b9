# An actor: MuJoCo environments rendered headless (EGL with Mesa, or OSMesa), no GPU, no torch.
FROM python:3.11-slim
ENV DEBIAN_FRONTEND=noninteractive PIP_NO_CACHE_DIR=1 PYTHONUNBUFFERED=1 MUJOCO_GL=egl
RUN apt-get update -qq && apt-get install -y -qq --no-install-recommends \
        libegl1 libgl1-mesa-dri libosmesa6 libglib2.0-0 \
    && rm -rf /var/lib/apt/lists/*
WORKDIR /src
COPY pyproject.toml setup.py README.md ./
COPY tadpole tadpole
COPY server server
COPY actor actor
COPY learner learner
COPY protos protos
COPY benchmarks benchmarks
COPY toy toy
RUN pip install -q ".[sim]"
# The actor id must be unique per process: the container's hostname plus its start time.
ENTRYPOINT ["sh", "-c", "exec python -m tadpole.actor.process --actor-id \"$(hostname)-$(date +%s)\" \"$@\"", "actor"]
