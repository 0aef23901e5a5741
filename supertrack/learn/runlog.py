"""What a training run writes as it goes, shared by SuperTrack's trainer and the PPO baseline:
``metrics.jsonl`` (one JSON row a log line), TensorBoard scalars under ``tb/``, the progress line,
and the call's budget (wall-clock minutes and/or iterations)."""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol


@dataclass
class Budget:
    """The budget of one ``run()`` call, counted from its start."""

    t0: float
    deadline: float  # time.time() at which to stop (inf: none)
    it0: int
    stop_at: int | None  # iteration at which to stop (None: none)

    @classmethod
    def start(cls, minutes: float | None, iterations: int | None, iteration: int) -> Budget:
        t0 = time.time()
        return cls(t0, t0 + 60.0 * minutes if minutes else math.inf, iteration,
                   iteration + iterations if iterations else None)

    def running(self, iteration: int) -> bool:
        return time.time() < self.deadline and (self.stop_at is None or iteration < self.stop_at)

    def rate(self, iteration: int) -> float:
        """Iterations per second so far."""
        return (iteration - self.it0) / max(time.time() - self.t0, 1e-9)

    def remaining_s(self, iteration: int) -> float:
        if self.deadline < math.inf:
            return max(self.deadline - time.time(), 0.0)
        return max(self.stop_at - iteration, 0) / max(self.rate(iteration), 1e-9)


class RunLog:
    """Appends rows to ``out/metrics.jsonl`` and TensorBoard, and prints the progress line."""

    def __init__(self, out: Path, progress=print):
        self.progress = progress
        self.metrics = open(Path(out) / "metrics.jsonl", "a")
        self.writer = _tensorboard(Path(out) / "tb")

    def write(self, row: dict, budget: Budget, groups: dict[str, dict[str, float]]) -> None:
        """``row`` holds ``iteration``, ``samples``, ``normalized_episode_length`` and the terms;
        ``groups`` the terms to show on the progress line (``{"wm": {...}, "pol": {...}}``)."""
        it = row["iteration"]
        its = budget.rate(it)
        row = {**row, "iterations_per_s": its}
        self.metrics.write(json.dumps(row) + "\n")
        self.metrics.flush()
        if self.writer is not None:
            for k, v in row.items():
                if k != "iteration" and isinstance(v, float | int) and math.isfinite(v):
                    self.writer.add_scalar(k, v, it)
        shown = " | ".join(f"{name} " + " ".join(f"{k.split('/')[-1]}={v:.3g}" for k, v in terms.items())
                           for name, terms in groups.items())
        self.progress(f"it {it:6d} | samples {row['samples']:9,d} | ep.len {row['normalized_episode_length']:.3f}"
                      f" | {its:.2f} it/s | ETA {budget.remaining_s(it) / 60:.1f} min | {shown}")

    def close(self) -> None:
        self.metrics.close()
        if self.writer is not None:
            self.writer.close()


def _tensorboard(path: Path):
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:  # tensorboard is a dependency; tolerate its absence in odd installs
        return None
    return SummaryWriter(str(path))


class Loop(Protocol):
    """A trainer, as :func:`drive` runs it."""

    iteration: int

    def prepare(self, budget: Budget) -> None:
        """Work before the first step (gathering data, calibrating), within ``budget``."""

    def step(self) -> dict:
        """One training iteration; returns its loss terms by name."""

    def write_log(self, terms: dict, budget: Budget) -> None:
        """One row of ``metrics.jsonl`` and TensorBoard, and the progress line."""

    def save(self) -> None:
        """Write the checkpoint."""

    def close(self) -> None:
        """Stop what runs beside the loop (the gym)."""


def drive(loop: Loop, budget: Budget, log_every_s: float, checkpoint_every_s: float, progress=print) -> dict:
    """The loop both trainers share: ``prepare``, then while the budget lasts ``step``, a log row
    every ``log_every_s`` and a checkpoint every ``checkpoint_every_s``; on the way out (budget
    spent, Ctrl-C or an error) ``close``, a last log row and a checkpoint, unless ``prepare`` did not
    finish (nothing was learned; a new run's folder is left without a checkpoint, so it can be
    started again). Returns the last terms."""
    terms: dict = {}
    prepared = False
    try:
        loop.prepare(budget)
        prepared = True
        last_log = last_ckpt = time.time()  # the cadences count from the first step
        while budget.running(loop.iteration):
            terms = loop.step()
            now = time.time()
            if now - last_log >= log_every_s:
                loop.write_log(terms, budget)
                last_log = now
            if now - last_ckpt >= checkpoint_every_s:
                loop.save()
                last_ckpt = now
    except KeyboardInterrupt:
        progress("interrupted: saving the checkpoint")
    finally:
        loop.close()
        if terms:
            loop.write_log(terms, budget)
        if prepared:
            loop.save()
    return terms
