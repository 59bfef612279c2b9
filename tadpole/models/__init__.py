"""Models shipped with the package: the toy cartpole diffusion model (`toy-cartpole/`)."""
