"""What several processes share and none of them owns: torch-free (no torch, diffusers, MuJoCo or gymnasium imports here)."""
