"""What several processes share and none of them owns.

Torch-free: no torch, diffusers, MuJoCo or gymnasium imports here.
"""
