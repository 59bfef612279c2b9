"""Shared fixtures: the tiny offline diffusion model, and in-process servers on port 0."""

from __future__ import annotations

import os

import numpy as np
import pytest

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")


@pytest.fixture(scope="session")
def tiny_model(tmp_path_factory) -> str:
    """A tiny random-weight SD pipeline, built offline by `make_tiny_model`."""
    from tadpole.server.tiny import make_tiny_model

    return str(make_tiny_model(tmp_path_factory.mktemp("models") / "tiny-sd"))


@pytest.fixture(scope="session")
def tiny_scorer(tiny_model):
    from tadpole.server.diffusion import DiffusionScorer

    return DiffusionScorer(tiny_model, device="cpu")


@pytest.fixture
def frames() -> np.ndarray:
    """Eight random 64x64 RGB frames."""
    return np.random.default_rng(0).integers(0, 256, (8, 64, 64, 3), dtype=np.uint8)


@pytest.fixture
def serve():
    """Start in-process RewardServers on port 0; stops them at the end of the test."""
    from tadpole.server.service import RewardServer, ServeConfig

    servers = []

    def start(scorer_factory=None, wait=True, **overrides):
        config = ServeConfig(**{"port": 0, "warmup": False, **overrides})
        server = RewardServer(config, scorer_factory)
        server.start()
        servers.append(server)
        if wait:
            server.wait_ready(60)
        return server

    yield start
    for server in servers:
        server.stop(0)
