"""A toy text-conditioned diffusion domain the project trains itself (cartpole frames).

`captions` (pole angle -> text), `data` (random states rendered fast at 64 x 64), `model`
(the UNet, schedule and pixel "VAE", and the folder `DiffusionScorer` loads), `train`
(`train-toy-model DIR`), `evaluate` (`eval-reward`: does the reward mean what the prompt
says?), `policies` (scripted cartpole policies of known merit), `metrics` (AUC, Spearman) and
`config` (the two commands' configs, light to import).
"""
