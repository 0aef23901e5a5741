"""The paper's experiments (§5, §6) at this machine's scale: ``supertrack experiment NAME``.

An experiment is a few variants of one training, each a list of ``--set`` settings, run with
:func:`supertrack.bench.learning.bench_learning` (the real ``train`` and ``eval``, several seeds,
snapshots evaluated) into ``<out>/<variant>/``; then ``NAME.json`` (each variant's curve and final
figures, median and worst over seeds, beside the paper's claim) and ``NAME.png`` (the variants'
median curves, the worst seed dashed). A variant already run is not run again (bench learning
reuses its folder), so an interrupted experiment picks up where it stopped.

The defaults (clip, minutes, seeds) keep each experiment inside an hour on a 2-core machine: one
seed of 7.5-10 minutes a variant, on walk, where the ``cpu`` preset tracks within 5 minutes. The
paper's runs are hours on a GPU; its claims are about the shape of the curves, which is what these
compare. Nothing here tunes a variant until it agrees.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

from supertrack.bench import learning
from supertrack.bench.compare import _cli, _last_json, _stream
from supertrack.bench.learning import bench_learning, figures, median_and_worst
from supertrack.bench.machine import machine_info
from supertrack.errors import SupertrackError
from supertrack.names import file_part


@dataclass(frozen=True)
class Variant:
    """One arm of an experiment: a label, the ``--set`` settings that make it, and what trains it
    (``train``, or ``baseline ppo`` for a PPO arm)."""

    label: str
    sets: tuple[str, ...] = ()
    method: str = "supertrack"


@dataclass(frozen=True)
class Experiment:
    """Variants of one training, the defaults that fit an hour here, and what the paper says."""

    name: str
    variants: tuple[Variant, ...]
    claim: str  # the paper's result, one sentence, with its figure
    data: str = "deepmimic:walk"
    minutes: float = 10.0
    seeds: int = 1
    snapshot_minutes: float = 2.5
    # Transfer: a base run trained first on ``base_data`` for ``base_minutes`` (seed 0); ``{base}`` in
    # a variant's settings is its folder, and the base is evaluated on ``data`` as it is (zero-shot).
    base_data: str | None = None
    base_minutes: float = 10.0
    open_loop: bool = False  # also each seed's world model open loop (bench world-model: 8 and 32 frames)
    # "compare": no variants; SuperTrack against PPO (bench compare, one seed), each evaluated per clip.
    kind: str = "learning"

    def describe(self) -> str:
        """Its arms and its defaults, one line (``experiment --help``), e.g. ``policy-lag (lag 1 / lag 15 /
        lag 100: 1 seed x 10 min on deepmimic:walk)``."""
        arms = "SuperTrack against PPO" if self.kind == "compare" else " / ".join(v.label for v in self.variants)
        base = f", after a {self.base_minutes:g}-min run on {self.base_data}" if self.base_data else ""
        seeds = f"{self.seeds} seed{'s' if self.seeds > 1 else ''}"
        return f"{self.name} ({arms}: {seeds} x {self.minutes:g} min on {self.data}{base})"


EXPERIMENTS: dict[str, Experiment] = {e.name: e for e in (
    Experiment("policy-lag", (Variant("lag 1", ("policy_lag=1",)), Variant("lag 15", ("policy_lag=15",)),
                              Variant("lag 100", ("policy_lag=100",))),
               "Fig. 11 (§5.1.6): SuperTrack learns as fast with the gym's policy 15 or 100 updates old as with 1."),
    Experiment("episode-drop", (Variant("keep 100%", ("keep_fraction=1.0",)),
                                Variant("keep 30%", ("keep_fraction=0.3",)),
                                Variant("PPO keep 100%", ("keep_fraction=1.0",), "ppo"),
                                Variant("PPO keep 30%", ("keep_fraction=0.3",), "ppo")),
               "Fig. 11: keeping 30% of the gathered episodes barely slows SuperTrack (PPO learns 2x slower)."),
    Experiment("seeds", (Variant("cpu preset"),),
               "Fig. 9: training is stable across seeds.", seeds=3, minutes=7.5),
    Experiment("loss-scale", (Variant("as calibrated"), Variant("w_lvel x5", ("loss_scale.lvel=5",))),
               "Fig. 9: a local-velocity weight 5x larger still trains stably (the weights are not fragile).",
               minutes=7.5),
    Experiment("targets", (Variant("offsets", ("gym.targets=offset",)),
                           Variant("absolute", ("gym.targets=absolute",))),
               "Fig. 15 (§6.2): offsets from the mocap learn faster and track more accurately than absolute PD "
               "targets."),
    Experiment("world-model", (Variant("accelerations", ("world_model.predicts=acceleration",)),
                               Variant("velocities", ("world_model.predicts=velocity",))),
               "Fig. 15 (§6.3): a world model that predicts accelerations trains a better policy than one that "
               "predicts velocities (its open-loop rollouts: Fig. 14).", open_loop=True),
    Experiment("windows", tuple(Variant(f"window {w}", (f"policy.window={w}",)) for w in (8, 16, 32, 64)),
               "Fig. 15 (§6.1): a policy window of 64 makes training unstable; 32 (the world model's 8) is "
               "stable on every task.", minutes=7.5),
    Experiment("target-velocity", (Variant("with", ("gym.target_velocity=true",)),
                                   Variant("without", ("gym.target_velocity=false",))),
               "Fig. 9 (§5.1.3, the simulators): SuperTrack's final performance is about the same where PD has no "
               "target velocity term (the Havok/Bullet case)."),
    Experiment("imbalance", (),
               "Fig. 11: with walk drawn 10x as often as the other clips, SuperTrack still learns the rare "
               "clips; PPO learns mostly to walk.",
               data="deepmimic:walk*10,run,jump,kick,punch", minutes=15.0, kind="compare"),
    Experiment("transfer", (Variant("from scratch"),
                            Variant("fine-tuned", ("init_from={base}", "freeze=policy-body", "policy.lr=1e-4")),
                            Variant("world model only", ("init_from={base}", "init_parts=world_model",
                                                         "policy.lr=1e-3", "world_model.lr=1e-3"))),
               "Fig. 12 (§5.2): a policy trained on walk and run, fine-tuned (all but its last layer frozen), "
               "tracks unseen stylised walks sooner than one trained from scratch; the world model alone "
               "transfers too.",
               data="deepmimic:jog,zombie_walk,stealthy_walk", minutes=5.0, base_data="deepmimic:walk,run"),
)}


def _cached_run(cmd: list[str], cached: Path, tag: str, progress, keep=lambda res: res) -> dict:
    """``keep`` of the JSON that the CLI command ``cmd`` prints, kept in ``cached`` (not run again)."""
    if cached.exists():
        return json.loads(cached.read_text())
    progress(f"[{tag}] {' '.join(cmd[2:])}")
    res = keep(_last_json(_stream(learning._start(cmd), f"[{tag}]", progress), tag))
    cached.write_text(json.dumps(res))
    return res


def _zero_shot(run: Path, data: str, episodes: int, cached: Path, progress) -> dict:
    """``eval RUN --data DATA`` of the run as it is (kept in ``cached``): the figures before any transfer."""
    return _cached_run(_cli("eval", str(run), "--data", data, "--episodes", str(episodes), "--max-seconds", "60",
                            "--no-plots", "--json"), cached, "zero-shot", progress, figures)


def _open_loop(run: Path, progress) -> dict:
    """``bench world-model RUN`` (kept in ``RUN/open_loop.json``): the world model's position error after 8
    and 32 frames on fresh episodes, and against constant-velocity extrapolation."""
    return _cached_run(_cli("bench", "world-model", str(run), "--json"), run / "open_loop.json", "open loop", progress,
                       lambda res: {k: v for k, v in res.items()
                                    if k.startswith(("pos_err_m_", "const_vel_pos_err_m_", "ratio_"))})


def _compare_per_clip(exp: Experiment, out: Path, minutes: float, data: str, episodes: int, progress) -> dict:
    """SuperTrack against PPO on ``data`` (bench compare), then each evaluated clip by clip."""
    from supertrack.bench.compare import METHODS, compare
    from supertrack.eval.plots import plot_compare_per_clip

    both = compare(data, minutes, 0, out, episodes=episodes, progress=progress)
    per_clip = {m: _cached_run(_cli("eval", str(out / m), "--per-clip", "--episodes", str(episodes), "--max-seconds",
                                    "60", "--no-plots", "--json"), out / f"{m}_per_clip.json", f"{m} per clip",
                               progress, lambda res: {k: v for k, v in res.items() if k in ("overall", "per_clip",
                                                                                            "per_tag")})
                for m in METHODS}
    png = plot_compare_per_clip({METHODS[m]: r for m, r in per_clip.items()}, out / f"{exp.name}.png",
                                f"experiment {exp.name}: {data}, {minutes:g} min each", exp.claim)
    result = {"experiment": exp.name, "claim": exp.claim, "data": data, "minutes": minutes, "seeds": 1,
              "eval": {"episodes_per_clip": episodes, "max_seconds": 60.0, "deterministic": True},
              "compare": {m: {k: both[m][k] for k in ("normalized_episode_length", "rot_err_rad", "iterations")}
                          for m in METHODS},
              "per_clip": per_clip, "png": str(png), **machine_info(os.cpu_count() or 1)}
    (out / f"{exp.name}.json").write_text(json.dumps(result, indent=1))
    return result


def run_experiment(name: str, out: str | Path, minutes: float | None = None, seeds: int | None = None,
                   data: str | None = None, episodes: int = 32, sets: list[str] | None = None,
                   progress=print) -> dict:
    """Run experiment ``name`` (see :data:`EXPERIMENTS`) into ``out``; returns what ``NAME.json`` holds.
    ``sets``: settings for every SuperTrack training of it (before each variant's own), e.g. smaller
    networks; a PPO arm takes its own settings only (the two configurations have other keys)."""
    if name not in EXPERIMENTS:
        raise SupertrackError(f"unknown experiment {name!r}; known: {list(EXPERIMENTS)}")
    exp = EXPERIMENTS[name]
    minutes = exp.minutes if minutes is None else minutes
    seeds = exp.seeds if seeds is None else seeds
    data = data or exp.data
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    common = list(sets or [])
    if exp.kind == "compare":
        if common:
            raise SupertrackError(f"experiment {name} compares the presets as they are: --set is not taken")
        return _compare_per_clip(exp, out, minutes, data, episodes, progress)
    extra, base = {}, None
    if exp.base_data:
        progress(f"[{name}] the base run: {exp.base_minutes:g} min on {exp.base_data}")
        bench_learning(exp.base_data, exp.base_minutes, 1, out / "base", common, snapshot_minutes=exp.base_minutes,
                       episodes=episodes, progress=progress)
        base = out / "base" / "seed0"
        extra["base"] = {"data": exp.base_data, "minutes": exp.base_minutes, "run": str(base),
                         "zero_shot": _zero_shot(base, data, episodes, out / "zero_shot.json", progress)}
    results = {}
    for i, v in enumerate(exp.variants):
        sets = (common if v.method == "supertrack" else []) + [item.replace("{base}", str(base)) for item in v.sets]
        progress(f"[{name}] variant {i + 1} of {len(exp.variants)}: {v.label} ({' '.join(sets) or 'defaults'}), "
                 f"{seeds} seed(s) x {minutes:g} min on {data}" + (" (PPO)" if v.method == "ppo" else ""))
        res = bench_learning(data, minutes, seeds, out / file_part(v.label), sets,
                             snapshot_minutes=min(exp.snapshot_minutes, minutes), episodes=episodes,
                             method=v.method, progress=progress)
        finals = {seed: s["final"] for seed, s in res["per_seed"].items()}  # each seed's last checkpoint
        results[v.label] = {
            "sets": sets, "method": v.method, "folder": str(out / file_part(v.label)), "summary": res["summary"],
            "final": median_and_worst(list(finals.values())),
            "minutes_to_0.5_median": res["minutes_to_0.5_median"],
            "minutes_to_0.95_median": res["minutes_to_0.95_median"],
            "iterations": [s["iterations"] for s in res["per_seed"].values()],
            "final_per_seed": finals,
        }
        if exp.open_loop:
            results[v.label]["open_loop"] = {seed: _open_loop(out / file_part(v.label) / seed, progress)
                                             for seed in res["per_seed"]}
    from supertrack.eval.plots import plot_experiment

    zero = extra["base"]["zero_shot"] if base else None
    png = plot_experiment({label: r["summary"] for label, r in results.items()}, out / f"{name}.png",
                          f"experiment {name}: {data}, {seeds} seed(s) x {minutes:g} min a variant", exp.claim,
                          {f"zero-shot ({exp.base_data}, {exp.base_minutes:g} min)": zero} if zero else None)
    result = {"experiment": name, "claim": exp.claim, "data": data, "minutes": minutes, "seeds": seeds,
              "sets": common, "eval": {"episodes": episodes, "max_seconds": 60.0, "deterministic": True},
              "variants": results, **extra, "png": str(png), **machine_info(os.cpu_count() or 1)}
    (out / f"{name}.json").write_text(json.dumps(result, indent=1))
    return result
