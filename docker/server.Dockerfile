# The reward server: diffusion models on a GPU. Weights are NOT baked in: mount a Hugging Face
# cache at /hf (docker-compose.yml does) or a model folder, and pass --model.
FROM nvidia/cuda:12.8.1-cudnn-runtime-ubuntu24.04
ENV DEBIAN_FRONTEND=noninteractive PIP_NO_CACHE_DIR=1 PYTHONUNBUFFERED=1 \
    HF_HOME=/hf HF_HUB_OFFLINE=1 TRANSFORMERS_OFFLINE=1
RUN apt-get update -qq && apt-get install -y -qq --no-install-recommends \
        python3 python3-venv python3-dev build-essential \
    && rm -rf /var/lib/apt/lists/* \
    && python3 -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH
WORKDIR /src
# torch first (its CUDA wheels are the big layer and change least)
RUN pip install -q "torch==2.13.0"
COPY pyproject.toml setup.py README.md ./
COPY tadpole tadpole
COPY server server
COPY actor actor
COPY learner learner
COPY protos protos
COPY benchmarks benchmarks
COPY toy toy
RUN pip install -q ".[server]"
EXPOSE 50051 8000
HEALTHCHECK --interval=10s --timeout=5s --start-period=600s --retries=3 \
    CMD python -c "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=4)"
ENTRYPOINT ["tadpole", "serve", "--host", "0.0.0.0", "--port", "50051", "--http-port", "8000"]
CMD ["--scorer", "diffusion", "--model", "stabilityai/stable-diffusion-2-1-base"]
