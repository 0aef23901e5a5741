"""``supertrack bench gatherers``: training iterations/s and gathered samples/s with the gym in the
learner's process (0 gatherers) and in 1, 2, ... Ray gatherers (``train --gatherers N``).

Each count is one real ``supertrack train`` process of the same settings, data, seed and minutes,
one after the other, so each has the machine to itself. The rates are over the run's log rows from
``warmup_s`` on (the compiles, Ray's start and the buffer's first fill left out): iterations and
samples between the first such row and the last, over the seconds between them. The ratios are
against the first count given (0, in-process, by default), measured in the same benchmark.
"""

from __future__ import annotations

import json
import shutil
import statistics
from pathlib import Path

import yaml

from supertrack.bench.compare import _cli, _last_json, _start, _stream
from supertrack.bench.machine import machine_info
from supertrack.errors import SupertrackError

COUNTS = (0, 1, 2)


def steady_rates(rows: list[dict], warmup_s: float) -> dict:
    """Iterations/s and samples/s between the first log row at ``warmup_s`` or later and the last,
    and the mean policy lag (updates) of those rows."""
    later = [r for r in rows if r["seconds"] >= warmup_s]
    if len(later) < 2 or later[-1]["seconds"] <= later[0]["seconds"]:
        raise SupertrackError(f"fewer than 2 log rows after {warmup_s:g} s of the run: give it more --minutes "
                              "(or less --warmup-s)")
    a, b = later[0], later[-1]
    dt = b["seconds"] - a["seconds"]
    lags = [r["gym/policy_lag_it"] for r in later if "gym/policy_lag_it" in r]
    return {"iterations_per_s": round((b["iteration"] - a["iteration"]) / dt, 3),
            "samples_per_s": round((b["samples"] - a["samples"]) / dt, 1),
            "over_s": round(dt, 1),
            "policy_lag_it": round(statistics.mean(lags), 2) if lags else None,
            "gatherer_restarts": int(b.get("gatherers/restarts", 0))}


def bench_gatherers(data: str, counts: tuple[int, ...], minutes: float, warmup_s: float, out: str | Path,
                    seed: int = 0, sets: list[str] | None = None, progress=print) -> dict:
    """Train ``minutes`` with each count of gatherers in turn (in ``out/gatherers<N>``, started afresh)
    and measure the steady rates; returns the JSON-ready figures."""
    out = Path(out)
    runs = []
    for n in counts:
        folder = out / f"gatherers{n}"
        if folder.exists():
            shutil.rmtree(folder)  # a rate needs a fresh run, never a resumed one
        cmd = _cli("train", "--data", data, "--minutes", f"{minutes:g}", "--out", str(folder), "--seed", str(seed),
                   "--json", *[a for s in sets or [] for a in ("--set", s)], *(["--gatherers", str(n)] if n else []))
        result = _last_json(_stream(_start(cmd), f"[{n} gatherers]", progress), "train")
        rows = [json.loads(line) for line in (folder / "metrics.jsonl").read_text().splitlines() if line.strip()]
        runs.append({"gatherers": n, **steady_rates(rows, warmup_s), "iterations": result["iterations"],
                     "samples": result["samples"], "learner_max_rss_mb": result["max_rss_mb"]})
    base = runs[0]
    for r in runs:
        for key in ("iterations_per_s", "samples_per_s"):
            r[key.replace("_per_s", "_ratio")] = round(r[key] / base[key], 3) if base[key] else None
    learner = yaml.safe_load((out / f"gatherers{counts[0]}" / "config.yaml").read_text())["learner_threads"]
    return {**machine_info(learner), "data": data, "minutes": minutes, "warmup_s": warmup_s, "seed": seed,
            "sets": list(sets or []), "baseline": f"{base['gatherers']} gatherers", "runs": runs}
