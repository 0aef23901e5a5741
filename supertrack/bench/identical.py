"""``supertrack bench identical RUN RUN [RUN ...]``: whether runs learned the same thing, to the bit.

A before/after that costs minutes instead of hours: train the same seed for the same iteration
budget with the old code and the new (``train --iterations N --seed S --set log_every_s=1e9`` in
each tree; a run with an iteration budget and the gym inline, as in the ``cpu`` preset, is
reproducible to the bit), then compare their checkpoints. Equal networks and optimiser states
after N iterations mean the change does not alter what training computes, so learning figures
measured with the old code hold for the new; a difference says only that it does, not by how much
it matters (that takes seeds and curves, ``bench learning``).
"""

from __future__ import annotations

from pathlib import Path

import torch

from supertrack.errors import SupertrackError
from supertrack.learn import checkpoint

PARTS = ("world_model", "policy", "policy_ema", "wm_opt", "pol_opt")  # what training changes, where a run holds it


def tensors(obj, prefix: str = ""):
    """``(name, tensor)`` for every tensor in nested dicts and lists."""
    if isinstance(obj, torch.Tensor):
        yield prefix, obj
    elif isinstance(obj, dict):
        for k, v in obj.items():
            yield from tensors(v, f"{prefix}.{k}" if prefix else str(k))
    elif isinstance(obj, list | tuple):
        for i, v in enumerate(obj):
            yield from tensors(v, f"{prefix}[{i}]")


def compare_part(a, b) -> dict:
    """``equal`` (same names, shapes, dtypes and values, to the bit), the largest absolute difference
    over the tensors both hold alike, and the names only one of them holds or holds in another shape."""
    ta, tb = dict(tensors(a)), dict(tensors(b))
    alike = [k for k in ta if k in tb and ta[k].shape == tb[k].shape and ta[k].dtype == tb[k].dtype]
    unlike = sorted((ta.keys() | tb.keys()) - set(alike))
    diff = max((float((ta[k].double() - tb[k].double()).abs().max()) for k in alike if ta[k].numel()), default=0.0)
    return {"equal": not unlike and all(torch.equal(ta[k], tb[k]) for k in alike), "max_abs_diff": diff,
            "tensors": len(alike), "unlike": unlike}


def compare_runs(runs: list[str | Path]) -> dict:
    """Every run's checkpoint against the first's, part by part (those of :data:`PARTS` that the
    first holds)."""
    if len(runs) < 2:
        raise SupertrackError("bench identical needs two runs or more")
    states = []
    for run in map(Path, runs):
        path = run / checkpoint.CHECKPOINT if run.is_dir() else run
        if not path.exists():
            raise SupertrackError(f"bench identical: no checkpoint in {run}")
        states.append(checkpoint.load(path))
    first = states[0]
    parts = [p for p in PARTS if p in first]
    count = (int(first["iteration"]), int(first["samples"]))
    against = []
    for run, st in zip(runs[1:], states[1:], strict=True):
        per_part = {p: compare_part(first[p], st[p]) if p in st else {"equal": False, "missing": True} for p in parts}
        same_count = (int(st["iteration"]), int(st["samples"])) == count
        against.append({"run": str(run), "iteration": int(st["iteration"]), "samples": int(st["samples"]),
                        "identical": same_count and all(v["equal"] for v in per_part.values()), "parts": per_part})
    return {"benchmark": "identical", "first": str(runs[0]), "iteration": int(first["iteration"]),
            "samples": int(first["samples"]), "against": against,
            "identical": all(a["identical"] for a in against)}
