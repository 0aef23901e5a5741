"""Tests of the loop both trainers share (runlog.drive): its order, its cadences, and what it saves on the way out."""

from __future__ import annotations

import pytest

from supertrack.learn.runlog import Budget, drive


class Loop:
    """A stand-in trainer that records what drive calls; ``fail_in`` names a method that raises."""

    def __init__(self, fail_in: str | None = None):
        self.calls: list[str] = []
        self.iteration = 0
        self.fail_in = fail_in

    def _call(self, name: str) -> None:
        self.calls.append(name)
        if name == self.fail_in:
            raise RuntimeError(f"{name} failed")

    def prepare(self, budget: Budget) -> None:
        self._call("prepare")

    def step(self) -> dict:
        self._call("step")
        self.iteration += 1
        return {"loss": 1.0}

    def write_log(self, terms: dict, budget: Budget) -> None:
        self.calls.append("log")

    def save(self) -> None:
        self.calls.append("save")

    def close(self) -> None:
        self.calls.append("close")


def test_drive_steps_then_closes_logs_and_saves():
    loop = Loop()
    drive(loop, Budget.start(None, 3, 0), log_every_s=1e9, checkpoint_every_s=1e9)
    assert loop.calls == ["prepare", "step", "step", "step", "close", "log", "save"]


def test_an_error_in_a_step_still_saves_what_was_learned():
    loop = Loop(fail_in="step")
    with pytest.raises(RuntimeError, match="step failed"):
        drive(loop, Budget.start(None, 3, 0), log_every_s=1e9, checkpoint_every_s=1e9)
    assert loop.calls == ["prepare", "step", "close", "save"]


def test_an_error_before_the_first_step_saves_no_checkpoint():
    """A failed prepare (PPO's calibration, the first gathering) closes the gym and leaves no iteration-0
    checkpoint behind, so a new run's folder can be started again without --resume."""
    loop = Loop(fail_in="prepare")
    with pytest.raises(RuntimeError, match="prepare failed"):
        drive(loop, Budget.start(None, 3, 0), log_every_s=1e9, checkpoint_every_s=1e9)
    assert loop.calls == ["prepare", "close"]
