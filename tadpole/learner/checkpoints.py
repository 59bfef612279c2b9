"""A run folder's checkpoints: versioned checkpoint-N folders, each switched to by one atomic
rename, and the newest whole one.
"""

from __future__ import annotations

import os
from pathlib import Path

CHECKPOINT = "checkpoint"


def _checkpoint_versions(run_dir: Path) -> list[int]:
    """The version numbers N of the RUN_DIR/checkpoint-N folders, ascending."""
    prefix = f"{CHECKPOINT}-"
    out = []
    for p in run_dir.glob(f"{prefix}*"):
        number = p.name[len(prefix) :]
        if number.isdigit() and p.is_dir():
            out.append(int(number))
    return sorted(out)


def latest_checkpoint(run_dir: Path) -> Path | None:
    """The newest whole checkpoint of a run folder, or None.

    A version folder appears only by the atomic rename of a fully written (fsynced)
    temporary folder, so every checkpoint-N is whole; the highest N is the newest. A run
    from before versioned checkpoints has a plain RUN_DIR/checkpoint folder instead.
    """
    versions = _checkpoint_versions(run_dir)
    if versions:
        return run_dir / f"{CHECKPOINT}-{versions[-1]:06d}"
    legacy = run_dir / CHECKPOINT
    if not legacy.is_symlink() and (legacy / "learner.json").exists():
        return legacy
    return None


def _write_synced(path: Path, text: str) -> None:
    with open(path, "w") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
