"""``supertrack bench push``: how hard a push a policy survives (DeepMimic's protocol, paper §5.1.7's kin).

Every character starts from a random reference frame (as in ``eval``), runs the policy
deterministically, and at ``at_s`` gets a horizontal force of the given size on its root body for
``duration_s`` (DeepMimic: 0.2 s on the pelvis), each in its own random direction (seeded; the
same directions and starts for every size). A character survives the push if it has not fallen
(the evaluation's rule) ``after_s`` after the push began. Reported for each size: the share of the
characters up when the push began that survive it, and the largest size that half of them, and
that all of them, survive. Our choices where DeepMimic's text leaves it open: a random direction
instead of forward and sideways, the force at the root body's origin, 2 s of tracking first.
"""

from __future__ import annotations

import math

import torch

from supertrack.bench.machine import machine_info
from supertrack.eval.evaluate import EvalConfig, evaluate
from supertrack.eval.run import Run

FORCES_N = (0.0, 100.0, 200.0, 300.0, 400.0, 600.0, 800.0, 1200.0)


def push_directions(n: int, seed: int) -> torch.Tensor:
    """``[n, 3]`` horizontal unit vectors, seeded."""
    angle = torch.rand(n, generator=torch.Generator().manual_seed(seed), dtype=torch.float64) * 2 * math.pi
    return torch.stack((angle.cos(), angle.sin(), torch.zeros(n, dtype=torch.float64)), dim=-1)


def survive_push(run: Run, force_n: float, episodes: int = 32, at_s: float = 2.0, duration_s: float = 0.2,
                 after_s: float = 4.0, seed: int = 0) -> dict:
    """One push size: ``up_at_push`` (the share up when it began), ``survived`` (of those, the share up
    ``after_s`` later) and the evaluation's figures over the whole ``at_s + after_s``."""
    fps = run.reference.fps
    start, stop = int(round(at_s * fps)), int(round((at_s + duration_s) * fps))
    force = push_directions(episodes, seed + 1) * force_n

    def perturb(frame: int, shard) -> None:
        if frame == start:
            shard.push(force)
        elif frame == stop:
            shard.push(None)

    res = evaluate(run.character, run.reference, run.models.policy, run.config.gym,
                   EvalConfig(episodes=episodes, max_seconds=at_s + after_s, seed=seed), perturb=perturb)
    dt = res["survival_curve_dt_s"]
    curve = res["survival_curve"]
    up = curve[min(len(curve) - 1, max(0, int(round(at_s / dt)) - 1))]
    end = curve[-1]
    return {"force_n": force_n, "up_at_push": up, "survived": round(end / up, 4) if up > 0 else None,
            "normalized_episode_length": res["normalized_episode_length"]}


def bench_push(run: Run, forces: tuple[float, ...] = FORCES_N, episodes: int = 32, at_s: float = 2.0,
               duration_s: float = 0.2, after_s: float = 4.0, seed: int = 0, progress=print) -> dict:
    """:func:`survive_push` for each size in ``forces``; the largest survived by half and by all (with
    every smaller size too)."""
    rows = []
    for f in forces:
        row = survive_push(run, f, episodes, at_s, duration_s, after_s, seed)
        rows.append(row)
        progress(f"  {f:7.0f} N for {duration_s:g} s: {row['survived'] if row['survived'] is not None else 'n/a'} "
                 f"survive (of the {row['up_at_push']:.2f} up when it came)")

    def largest(share: float) -> float | None:
        """The largest size that it and every smaller size leave at least ``share`` up."""
        best = None
        for r in sorted(rows, key=lambda r: r["force_n"]):
            if r["survived"] is None or r["survived"] < share:
                break
            best = r["force_n"]
        return best

    return {"benchmark": "push", "run": str(run.path), "iteration": run.iteration, "episodes": episodes,
            "at_s": at_s, "duration_s": duration_s, "after_s": after_s, "seed": seed, "pushes": rows,
            "largest_survived_by_half_n": largest(0.5), "largest_survived_by_all_n": largest(1.0),
            **machine_info(torch.get_num_threads())}
