"""Checkpoints written atomically: a kill at any moment leaves the previous or the new one whole."""

from __future__ import annotations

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


RESUME_ONLY = ("wm_opt", "pol_opt", "torch_rng")  # what a checkpoint holds only to resume training


def networks(state: dict) -> dict:
    """A checkpoint without what only resuming needs: what a snapshot or ``best.pt`` holds."""
    return {k: v for k, v in state.items() if k not in RESUME_ONLY}


def load(path: Path) -> dict:
    return torch.load(Path(path), map_location="cpu", weights_only=False)


def all_finite(module: torch.nn.Module) -> bool:
    """Whether every parameter and buffer of ``module`` is finite."""
    return all(bool(torch.isfinite(t).all()) for t in (*module.parameters(), *module.buffers())
               if t.is_floating_point())
