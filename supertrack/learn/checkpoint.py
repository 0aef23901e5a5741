"""Checkpoints written atomically: a kill at any moment leaves the previous or the new one whole."""

from __future__ import annotations

import math
import os
from pathlib import Path

import torch

CHECKPOINT = "checkpoint.pt"
BEST = "best.pt"  # the networks when the training curve was highest (see Trainer._keep_best)


def save_atomic(obj: dict, path: Path) -> None:
    """``torch.save`` to a temporary file in the same folder, flush it to disk, then rename."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        torch.save(obj, f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    dir_fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


RESUME_ONLY = ("wm_opt", "pol_opt", "torch_rng", "rsl_rl")  # what a checkpoint holds only to resume training
SNAPSHOTS = "snapshots"  # the folder of a run's snapshots, ``<minutes>min.pt`` each


def networks(state: dict) -> dict:
    """A checkpoint without what only resuming needs: what a snapshot or ``best.pt`` holds."""
    return {k: v for k, v in state.items() if k not in RESUME_ONLY}


def save_snapshot(run: Path, networks: dict, minutes: float) -> Path:
    """Keep ``networks`` (see :func:`networks`) as the snapshot of ``minutes`` in ``run/snapshots/``:
    a checkpoint that ``supertrack eval RUN --checkpoint NAME`` takes."""
    folder = Path(run) / SNAPSHOTS
    folder.mkdir(exist_ok=True)
    path = folder / f"{minutes:06.2f}min.pt"
    save_atomic({**networks, "minutes": minutes}, path)
    return path


class SnapshotClock:
    """When a run keeps its next snapshot: every ``every_s`` seconds of the run's wall-clock, resumes
    included (``seconds_before``: what the run held when this process started); 0 is never."""

    def __init__(self, every_s: float, seconds_before: float = 0.0):
        self.every_s = every_s
        self._next_s = self._after(seconds_before)

    def _after(self, seconds: float) -> float:
        return (seconds // self.every_s + 1) * self.every_s if self.every_s > 0 else math.inf

    def due(self, seconds: float) -> bool:
        """Whether a snapshot is due at ``seconds``; if so, the next is counted from there."""
        if seconds < self._next_s:
            return False
        self._next_s = self._after(seconds)
        return True


def load(path: Path) -> dict:
    return torch.load(Path(path), map_location="cpu", weights_only=False)


def all_finite(module: torch.nn.Module) -> bool:
    """Whether every parameter and buffer of ``module`` is finite."""
    return all(bool(torch.isfinite(t).all()) for t in (*module.parameters(), *module.buffers())
               if t.is_floating_point())
