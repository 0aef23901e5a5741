"""SuperTrack against the PPO baseline on the same data, for the same wall-clock budget each.

Each step is the real command in its own process, one after the other so that each training has
the machine to itself: ``supertrack train --preset cpu``, ``supertrack baseline ppo``, then
``supertrack eval`` of both (same episodes, horizon and seed; the two evaluations run side by side,
one thread each). A step whose output is already in the folder (``<name>.done.json``) is not run
again, so an interrupted comparison picks up where it stopped; a run in the folder trained with
other settings (a preset changed since, another seed) or for fewer minutes is an error, never
reused as if it were this comparison's.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

from supertrack.baseline import config as ppo_config
from supertrack.bench.machine import machine_info
from supertrack.errors import SupertrackError
from supertrack.eval.plots import plot_compare
from supertrack.learn import checkpoint
from supertrack.learn import config as st_config

METHODS = {"supertrack": "SuperTrack (cpu preset)", "ppo": "PPO (rsl_rl, Table 3)"}
RATIO_KEYS = ("normalized_episode_length", "survival_10s", "pos_err_l_m", "pos_err_w_m", "rot_err_rad")


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "supertrack.cli", *args]


def _stream(proc: subprocess.Popen, prefix: str, progress) -> list[str]:
    lines = []
    for line in proc.stdout:
        line = line.rstrip("\n")
        lines.append(line)
        progress(f"{prefix} {line}")
    if proc.wait() != 0:
        raise SupertrackError(f"{prefix} `{' '.join(proc.args)}` failed with exit status {proc.returncode}")
    return lines


def _start(cmd: list[str]) -> subprocess.Popen:
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, bufsize=1)


def _last_json(lines: list[str], what: str) -> dict:
    for line in reversed(lines):
        if line.startswith("{"):
            return json.loads(line)
    raise SupertrackError(f"{what} printed no JSON line")


def check_settings(run: Path, saved, wanted) -> None:
    """Refuse a run folder whose saved config is not ``wanted``, naming the settings that differ:
    the bench commands reuse what their folders hold, and a folder trained under other settings (a
    preset that has changed since) must not pass for a run of the settings asked for."""
    diff = st_config.differences(saved, wanted)
    if diff:
        raise SupertrackError(f"{run} was trained with other settings than this benchmark asks for (the run's -> "
                              f"asked for: {'; '.join(diff)}): pass another --out, or remove {run}")


def ratio(a: float | None, b: float | None) -> float | None:
    """``a / b``; None where it is undefined (``b`` zero or missing)."""
    if a is None or b is None or b == 0:
        return None
    return a / b


def flat_figures(ev: dict) -> dict:
    """The figures compared: normalised episode length, survival at 10 s, position and joint rotation errors."""
    return {"normalized_episode_length": ev["normalized_episode_length"],
            "survival_10s": ev["survival"].get("10s"),
            "pos_err_l_m": ev["pos_err_l_m"], "pos_err_w_m": ev["pos_err_w_m"], "rot_err_rad": ev["rot_err_rad"]}


def compare(data: str, minutes: float, seed: int, out: str | Path, episodes: int = 64, max_seconds: float = 60.0,
            progress=print) -> dict:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    train = {
        "supertrack": _cli("train", "--data", data, "--preset", "cpu", "--minutes", str(minutes), "--seed",
                           str(seed), "--out", str(out / "supertrack"), "--json"),
        "ppo": _cli("baseline", "ppo", "--data", data, "--minutes", str(minutes), "--seed", str(seed),
                    "--out", str(out / "ppo"), "--json"),
    }
    wanted = {"supertrack": (st_config.load_yaml, st_config.fresh("cpu", data, seed)),
              "ppo": (ppo_config.load_yaml, ppo_config.fresh(data, seed))}
    trained = {}
    for name, cmd in train.items():
        done = out / f"{name}.done.json"
        run = out / name
        if (run / "config.yaml").exists():
            load, cfg = wanted[name]
            check_settings(run, load(run / "config.yaml"), cfg)
        if done.exists() and (run / "checkpoint.pt").exists():
            held = float(checkpoint.load(run / "checkpoint.pt")["seconds"]) / 60
            if held < minutes - 1.0 / 60:
                raise SupertrackError(f"{run} was trained for {held:.1f} min, not the {minutes:g} asked for: pass "
                                      f"another --out, or remove {out}")
        if done.exists():
            progress(f"[{name}] already trained ({done}); not training again")
            trained[name] = json.loads(done.read_text())
            continue
        if (out / name / "checkpoint.pt").exists():
            raise SupertrackError(f"{out / name} holds an unfinished run: remove it (or the whole {out}) and rerun")
        progress(f"[{name}] {' '.join(cmd[2:])}")
        trained[name] = _last_json(_stream(_start(cmd), f"[{name}]", progress), f"{name} training")
        done.write_text(json.dumps(trained[name]))

    evals = {}
    procs = {}
    for name in METHODS:
        cmd = _cli("eval", str(out / name), "--episodes", str(episodes), "--max-seconds", str(max_seconds),
                   "--seed", str(seed), "--json")
        progress(f"[{name} eval] {' '.join(cmd[2:])}")
        procs[name] = _start(cmd)
    for name, proc in procs.items():
        evals[name] = _last_json(_stream(proc, f"[{name} eval]", progress), f"{name} evaluation")

    png = plot_compare({METHODS[n]: (out / n / "metrics.jsonl", evals[n]) for n in METHODS}, out / "compare.png",
                       f"SuperTrack vs PPO: {data}, {minutes:g} min each")
    st, ppo = flat_figures(evals["supertrack"]), flat_figures(evals["ppo"])
    return {
        "benchmark": "compare", "data": data, "minutes": minutes, "seed": seed,
        "eval": {"episodes": episodes, "max_seconds": max_seconds, "seed": seed},
        "supertrack": {**evals["supertrack"], "iterations": trained["supertrack"]["iterations"],
                       "samples": trained["supertrack"]["samples"]},
        "ppo": {**evals["ppo"], "iterations": trained["ppo"]["iterations"], "samples": trained["ppo"]["samples"]},
        "ratio_supertrack_over_ppo": {k: ratio(st[k], ppo[k]) for k in RATIO_KEYS},
        "compare_png": str(png),
        **machine_info(os.cpu_count() or 1),
    }
