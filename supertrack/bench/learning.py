"""How fast and how reliably the policy learns: several seeds, each trained with the real ``train``
command and evaluated with the real ``eval`` at snapshots taken every few minutes of wall-clock.

Each seed is one ``supertrack train`` process (``--set snapshot_every_s=...``; the minutes count
from the start of training, compile included), one after the other so each has the machine to
itself. Its snapshots, its last checkpoint and its ``best.pt`` (the networks when the training
curve peaked) are then evaluated deterministically, two at a time (each evaluation is one thread).
A seed already trained for the whole budget, and an evaluation already written
(``evals/<snapshot>.json``), are not run again, so an interrupted benchmark picks up where it
stopped. A seed trained for less (an interrupted run, or an earlier benchmark of fewer minutes)
is continued with ``train --resume`` up to the budget: its snapshots so far are kept, and the
minutes after the resume include a second compile and the refill of the buffer (the buffer is not
saved). A seed's folder whose ``config.yaml`` is not what this benchmark would train (another
preset, another ``--set``, a preset that has changed since) is an error that names the settings,
never reused as if it were current.

``method="ppo"`` does the same with ``supertrack baseline ppo`` (its one configuration, Table 3,
with ``--set``; no preset): the PPO arms of an experiment get the same snapshots and evaluations.

A run trained with ``policy.ema`` is evaluated with its average of the policy's weights, as ``eval``
does; ``raw_policy=True`` evaluates the trained weights instead (``eval --raw-policy``, into
``evals_raw/`` and ``learning_raw.json``). The average does not change what is trained, so the
benchmark run twice on the same folder, with and without it, compares the two on the same seeds.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import statistics
from pathlib import Path

from supertrack.baseline import config as ppo_config
from supertrack.bench.compare import _cli, _last_json, _start, _stream, check_settings
from supertrack.bench.machine import machine_info
from supertrack.errors import SupertrackError
from supertrack.learn import checkpoint, config

THRESHOLDS = (0.5, 0.95)
HIGHER_IS_BETTER = ("normalized_episode_length", "survival_10s", "survival_60s")
LOWER_IS_BETTER = ("pos_err_l_m", "rot_err_rad")
METHODS = ("supertrack", "ppo")
EVALS_DIRS = ("evals", "evals_raw")  # a run's evaluations: of what eval loads, of the trained weights (--raw-policy)


def evals_dir(raw_policy: bool) -> str:
    """The folder of a run's evaluations: ``evals_raw`` of the trained weights, ``evals`` of what eval loads."""
    return EVALS_DIRS[1] if raw_policy else EVALS_DIRS[0]


def figures(ev: dict) -> dict:
    """The figures a learning curve follows, from one ``eval --json`` result."""
    return {"normalized_episode_length": ev["normalized_episode_length"],
            "survival_10s": ev["survival"].get("10s"), "survival_60s": ev["survival"].get("60s"),
            "pos_err_l_m": ev["pos_err_l_m"], "rot_err_rad": ev["rot_err_rad"]}


def first_minutes(curve: list[dict], threshold: float, key: str = "normalized_episode_length") -> float | None:
    """Minutes of the first point whose ``key`` reaches ``threshold`` (None: never)."""
    return next((p["minutes"] for p in curve if p[key] is not None and p[key] >= threshold), None)


def summarise(curves: dict[str, list[dict]], step_min: float) -> list[dict]:
    """Median and worst over seeds at each nominal time (points rounded to ``step_min``); worst is the
    lowest for episode length and survival, the highest for errors."""
    by_time: dict[float, list[dict]] = {}
    for curve in curves.values():
        for p in curve:
            by_time.setdefault(round(p["minutes"] / step_min) * step_min, []).append(p)
    return [{"minutes": t, **median_and_worst(by_time[t])} for t in sorted(by_time)]


def median_and_worst(points: list[dict]) -> dict:
    """``seeds`` and, for each figure, its median and worst over ``points`` (one a seed)."""
    row: dict = {"seeds": len(points)}
    for k in (*HIGHER_IS_BETTER, *LOWER_IS_BETTER):
        vals = [p[k] for p in points if p[k] is not None]
        if vals:
            row[f"{k}_median"] = statistics.median(vals)
            row[f"{k}_worst"] = min(vals) if k in HIGHER_IS_BETTER else max(vals)
    return row


def _trained_minutes(run: Path, wanted, load=config.load_yaml) -> float | None:
    """The minutes of training that ``run`` holds (``None``: no checkpoint, nothing to continue);
    an error when its ``config.yaml`` (read by ``load``) is not ``wanted``."""
    ckpt = run / checkpoint.CHECKPOINT
    if not ckpt.exists():
        return None
    saved = run / "config.yaml"
    if not saved.exists():
        raise SupertrackError(f"{run} holds a checkpoint but no config.yaml: remove it, or pass another --out")
    check_settings(run, load(saved), wanted)
    return float(checkpoint.load(ckpt)["seconds"]) / 60.0


def _keep_as_snapshot(run: Path, minutes: float) -> None:
    """Before a run is continued, keep its last checkpoint's networks as the snapshot of ``minutes``,
    unless a snapshot of (within 0.1 min of) that time is there: the curve keeps that point."""
    snapshots = run / "snapshots"
    if any(abs(float(checkpoint.load(p)["minutes"]) - minutes) <= 0.1 for p in snapshots.glob("*.pt")):
        return
    checkpoint.save_snapshot(run, checkpoint.networks(checkpoint.load(run / checkpoint.CHECKPOINT)), minutes)


def _points(run: Path) -> list[tuple[str, float, int | None]]:
    """``(checkpoint argument, minutes, iteration)`` of every snapshot and of the last checkpoint (a
    snapshot taken in the run's last seconds is the last checkpoint, and is left out)."""
    last = checkpoint.load(run / checkpoint.CHECKPOINT)
    last_minutes = float(last["seconds"]) / 60
    pts = []
    for snap in sorted((run / "snapshots").glob("*.pt")):
        state = checkpoint.load(snap)
        minutes = float(state["minutes"])
        if last_minutes - minutes > 0.1:
            pts.append((snap.name, minutes, _iteration(state)))
    return [*pts, (str(run / checkpoint.CHECKPOINT), last_minutes, _iteration(last))]


def _iteration(state: dict) -> int | None:
    """The training iteration a checkpoint or snapshot was kept at (``None`` where it does not say)."""
    return int(state["iteration"]) if "iteration" in state else None


def _evaluate(run: Path, points: list[tuple[str, float, int | None]], episodes: int, max_seconds: float, progress,
              parallel: int = 2, raw_policy: bool = False) -> list[dict]:
    evals = run / evals_dir(raw_policy)
    evals.mkdir(exist_ok=True)
    results: dict[str, dict] = {}
    todo = []
    for name, minutes, _ in points:
        cached = evals / f"{Path(name).stem}.json"
        if cached.exists():
            results[name] = json.loads(cached.read_text())
        else:
            todo.append((name, minutes, cached))
    while todo:
        batch, todo = todo[:parallel], todo[parallel:]
        procs = []
        for name, minutes, cached in batch:
            cmd = _cli("eval", str(run), "--checkpoint", name, "--episodes", str(episodes), "--max-seconds",
                       str(max_seconds), "--no-plots", "--json", *(("--raw-policy",) if raw_policy else ()))
            progress(f"[{run.name} eval {minutes:.1f} min] {' '.join(cmd[2:])}")
            procs.append((name, cached, _start(cmd)))
        for name, cached, proc in procs:
            res = _last_json(_stream(proc, f"[{run.name} eval]", lambda m: None), f"eval of {name}")
            cached.write_text(json.dumps(res))
            results[name] = res
    return [{"minutes": round(minutes, 2), "iteration": it, **figures(results[name])} for name, minutes, it in points]


def bench_learning(data: str, minutes: float, seeds: int, out: str | Path, sets: list[str] | None = None,
                   preset: str = "cpu", snapshot_minutes: float = 2.5, episodes: int = 32,
                   max_seconds: float = 60.0, first_seed: int = 0, method: str = "supertrack",
                   raw_policy: bool = False, progress=print) -> dict:
    """Train ``seeds`` seeds for ``minutes`` each and evaluate every snapshot; see the module doc."""
    if seeds < 1 or minutes <= 0 or snapshot_minutes <= 0:
        raise SupertrackError("bench learning needs --seeds >= 1, --minutes > 0 and --snapshot-minutes > 0")
    if method not in METHODS:
        raise SupertrackError(f"bench learning: unknown method {method!r}; known: {list(METHODS)}")
    if method == "ppo" and preset != "cpu":
        raise SupertrackError("bench learning: the PPO baseline has one configuration (Table 3); --preset is "
                              "SuperTrack's")
    ppo = method == "ppo"
    trainer = ("baseline", "ppo") if ppo else ("train",)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    sets = list(sets or [])
    curves: dict[str, list[dict]] = {}
    bests: dict[str, dict] = {}
    iterations: dict[str, int] = {}
    for seed in range(first_seed, first_seed + seeds):
        run = out / f"seed{seed}"
        snapshot_set = f"snapshot_every_s={60.0 * snapshot_minutes}"
        try:
            fresh = ppo_config.fresh(data, seed) if ppo else config.fresh(preset, data, seed)
            wanted = config.apply_overrides(fresh, [snapshot_set, *sets])
        except ValueError as e:
            raise SupertrackError(str(e)) from None
        done = _trained_minutes(run, wanted, ppo_config.load_yaml if ppo else config.load_yaml)
        if done is not None and done >= minutes - 1.0 / 60:
            progress(f"[seed{seed}] already trained for {minutes:g} min ({run}); not training again")
        else:
            if done is None:
                if run.exists():
                    progress(f"[seed{seed}] {run} holds no checkpoint: starting it again")
                    shutil.rmtree(run)
                cmd = _cli(*trainer, "--data", data, *(() if ppo else ("--preset", preset)), "--minutes",
                           str(minutes), "--seed", str(seed), "--out", str(run), "--set", snapshot_set,
                           *[a for s in sets for a in ("--set", s)], "--json")
            else:
                progress(f"[seed{seed}] {run} holds {done:.2f} of the {minutes:g} min: continuing it (--resume)")
                _keep_as_snapshot(run, done)
                for stale in ("checkpoint.json", "best.json"):  # the evaluations of networks about to change
                    for evals in EVALS_DIRS:
                        (run / evals / stale).unlink(missing_ok=True)
                cmd = _cli(*trainer, "--out", str(run), "--resume", "--minutes", f"{minutes - done:.4f}", "--json")
            progress(f"[seed{seed}] {' '.join(cmd[2:])}")
            _stream(_start(cmd), f"[seed{seed}]", progress)
        curves[f"seed{seed}"] = _evaluate(run, _points(run), episodes, max_seconds, progress, raw_policy=raw_policy)
        iterations[f"seed{seed}"] = curves[f"seed{seed}"][-1]["iteration"]  # the last point is the last checkpoint
        best = run / checkpoint.BEST
        if best.exists():
            kept = checkpoint.load(best)
            point = _evaluate(run, [(str(best), float(kept["minutes"]), _iteration(kept))], episodes, max_seconds,
                              progress, raw_policy=raw_policy)[0]
            bests[f"seed{seed}"] = {**point, "training_curve": round(float(kept["normalized_episode_length"]), 4)}

    per_seed = {}
    for name, curve in curves.items():
        per_seed[name] = {"iterations": iterations[name], "final": curve[-1], "curve": curve,
                          **({"best": bests[name]} if name in bests else {}),
                          **{f"minutes_to_{t}": first_minutes(curve, t) for t in THRESHOLDS}}
    reached = {t: [s[f"minutes_to_{t}"] for s in per_seed.values()] for t in THRESHOLDS}
    from supertrack.eval.plots import plot_learning

    title = (f"{data}, " + ("PPO" if ppo else f"preset {preset}") + (f", {' '.join(sets)}" if sets else "")
             + (", trained weights (not their average)" if raw_policy else ""))
    stem = "learning_raw" if raw_policy else "learning"
    png = plot_learning(curves, out / f"{stem}.png", title)
    result = {
        "benchmark": "learning", "method": method, "data": data, "preset": None if ppo else preset, "sets": sets,
        "minutes": minutes, "seeds": seeds,
        "eval": {"episodes": episodes, "max_seconds": max_seconds, "deterministic": True, "raw_policy": raw_policy},
        "per_seed": per_seed,
        "summary": summarise(curves, snapshot_minutes),
        **{f"minutes_to_{t}_median": _median_or_none(v) for t, v in reached.items()},
        **{f"minutes_to_{t}_worst": (None if any(x is None for x in v) else max(v)) for t, v in reached.items()},
        "learning_png": str(png),
        **machine_info(os.cpu_count() or 1),
    }
    (out / f"{stem}.json").write_text(json.dumps(result, indent=1))
    return result


def _median_or_none(values: list[float | None]) -> float | None:
    """The median, with a seed that never got there counted as never (None if half or more never did)."""
    ranked = sorted((math.inf if v is None else v) for v in values)
    m = statistics.median(ranked) if ranked else math.inf
    return None if m == math.inf else m
