"""A toy text-conditioned diffusion domain the project trains itself (cartpole frames)."""
