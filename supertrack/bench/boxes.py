"""``supertrack bench boxes``: how heavy a thrown box a policy takes (paper §5.1.7, Fig. 13).

Each run is evaluated as ``eval`` does (deterministic, random reference starts, the same starts for
every mass), with a box of each mass thrown at every character once a second at 5 m/s
(:mod:`supertrack.sim.boxes`; in the shard, :meth:`~supertrack.sim.shard.GymShard.advance`). The
figure is the paper's: normalised episode length against box mass, one line a policy (SuperTrack's
and PPO's, say, trained the same minutes on the same clip: ``bench compare`` makes such a pair).
Our choices where the paper says nothing: 0.2 m cubes from 2 m away, from a random horizontal
direction, at the chest (halfway between root and head), aimed where it will be on arrival.
"""

from __future__ import annotations

import dataclasses

import torch

from supertrack.bench.machine import machine_info
from supertrack.eval.evaluate import EvalConfig, evaluate
from supertrack.eval.run import Run

MASSES_KG = (0.0, 1.0, 2.0, 5.0, 10.0, 20.0)


def survive_boxes(run: Run, mass_kg: float, episodes: int = 32, max_seconds: float = 10.0, seed: int = 0) -> dict:
    """One mass: the evaluation's figures with ``mass_kg`` boxes thrown (the run's other box settings)."""
    gym = run.config.gym
    gym = dataclasses.replace(gym, boxes=dataclasses.replace(gym.boxes, mass=mass_kg))
    res = evaluate(run.character, run.reference, run.models.policy, gym,
                   EvalConfig(episodes=episodes, max_seconds=max_seconds, seed=seed))
    keep = ("normalized_episode_length", "normalized_episode_length_ci95", "survival", "mean_survival_s",
            "pos_err_l_m", "rot_err_rad")
    return {"mass_kg": mass_kg, **{k: res[k] for k in keep}}


def heaviest_at_half(rows: list[dict]) -> float | None:
    """The heaviest mass of ``rows`` (lightest first) that it and every lighter one keep at least half of
    the lightest's normalised episode length; None if the lightest's is 0."""
    base, best = rows[0]["normalized_episode_length"], None
    if base <= 0:
        return None
    for r in rows:
        if r["normalized_episode_length"] < 0.5 * base:
            break
        best = r["mass_kg"]
    return best


def bench_boxes(runs: list[Run], masses: tuple[float, ...] = MASSES_KG, episodes: int = 32,
                max_seconds: float = 10.0, seed: int = 0, progress=print) -> dict:
    """:func:`survive_boxes` of each run at each mass (in the order given, lightest first); the heaviest
    each run takes keeping at least half of its episode length at the lightest (with every lighter one)."""
    out = []
    for run in runs:
        progress(f"{run.path} ({run.algorithm}, iteration {run.iteration}):")
        rows = []
        for m in masses:
            row = survive_boxes(run, m, episodes, max_seconds, seed)
            rows.append(row)
            progress(f"  {m:5g} kg: normalised episode length {row['normalized_episode_length']:.3f} "
                     f"(+-{row['normalized_episode_length_ci95']:.3f}), mean survival {row['mean_survival_s']:.1f} s")
        out.append({"run": str(run.path), "algorithm": run.algorithm, "iteration": run.iteration, "masses": rows,
                    "heaviest_at_half_kg": heaviest_at_half(rows)})
    box = runs[0].config.gym.boxes
    return {"benchmark": "boxes", "episodes": episodes, "max_seconds": max_seconds, "seed": seed,
            "box": {"size_m": box.size, "speed_m_s": box.speed, "distance_m": box.distance, "every_s": box.every_s,
                    "aim": "the chest (halfway between root and head) where it will be on arrival, from a random "
                           "horizontal direction"},
            "runs": out, **machine_info(torch.get_num_threads())}
