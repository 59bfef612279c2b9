"""TADPoLe reward service: dense RL rewards from frozen text-conditioned diffusion models."""

__version__ = "0.1.0"
