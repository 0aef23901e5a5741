"""Tests of the Ray gatherers on the synthetic character, on a local Ray of 2 CPUs: their episodes have
the in-process gym's layout and fill the buffer, the policy version on episodes follows the learner's
weights, a killed gatherer is replaced while the others go on, one that cannot start stops the run
with its error, and a Trainer with 2 gatherers trains and logs the policy lag."""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import pytest
import torch
from test_trainer import tiny_config

from supertrack.character.character import Character
from supertrack.character.reference import Reference
from supertrack.errors import SupertrackError
from supertrack.learn.buffer import Buffer
from supertrack.learn.config import GathererConfig
from supertrack.learn.trainer import Trainer, build_models, empty_stats
from supertrack.sim.gym import Gym

ray = pytest.importorskip("ray")


@pytest.fixture(scope="module")
def local_ray():
    """One local Ray for the module (starting one takes seconds); gatherers then join it."""
    from supertrack.learn.gatherers import start_local_ray

    start_local_ray(2)
    yield ray
    ray.shutdown()


def make_gatherers(character, reference, messages: list[str], count: int = 2, version: int = 0, **gym_changes):
    from supertrack.learn.gatherers import Gatherers

    cfg = tiny_config()
    gym_cfg = dataclasses.replace(cfg.gym, compile=False, **gym_changes)  # compiling would take each actor minutes
    policy = build_models(cfg, character, empty_stats(character)).policy
    return Gatherers(character, reference, gym_cfg, GathererConfig(count=count), policy, zero=True, sigma=0.1,
                     seed=3, steps_per_pull=4, throttled=True, version=version, progress=messages.append), policy


def gather(g, episodes: int, timeout_s: float = 120.0) -> list:
    """Feed and drain until ``episodes`` episodes are back."""
    out, t0 = [], time.time()
    while len(out) < episodes:
        assert time.time() - t0 < timeout_s, f"only {len(out)} episodes in {timeout_s} s"
        g.feed()
        out += g.drain(wait_s=0.5)
    return out


def test_two_gatherers_fill_the_buffer_with_in_process_episodes(local_ray, character: Character,
                                                                 reference: Reference):
    messages: list[str] = []
    g, policy = make_gatherers(character, reference, messages)
    try:
        assert not g.started_ray and g._sizes == [4, 4]
        got = gather(g.start(), 6)
        gym = Gym(character, reference, dataclasses.replace(tiny_config().gym, compile=False))
        try:
            local = []
            while not local:
                local = gym.step(steps=10)
        finally:
            gym.close()
        ep, kept = got[0]
        assert kept is True and ep.layout == local[0].layout and ep.rows.dtype == local[0].rows.dtype
        assert ep.rows.shape[1] == local[0].rows.shape[1] and ep.policy_version == 0
        assert g.samples > 0 and g.samples % 16 == 0  # pulls of 4 steps of 4 characters
        buf = Buffer(2000, character.num_bodies, character.num_joints)
        for e, _ in got:
            buf.add(e, stamp=0)
        assert buf.size == sum(e.length for e, _ in got)
        # New weights: later episodes are stamped with their version.
        with torch.no_grad():
            policy.net[-1].bias.add_(0.01)
        g.update_policy(policy, 7)
        later = gather(g, 1)
        deadline = time.time() + 120
        while not any(e.policy_version == 7 for e, _ in later):
            assert time.time() < deadline
            later += gather(g, 1)
        assert {e.policy_version for e, _ in later} <= {0, 7}
        assert all(s.version == 7 for s in g.slots)
    finally:
        g.stop()


def test_a_killed_gatherer_is_replaced_and_gathering_goes_on(local_ray, character: Character,
                                                             reference: Reference):
    messages: list[str] = []
    g, _ = make_gatherers(character, reference, messages, version=5)  # as a run resumed at iteration 5 starts them
    try:
        got = gather(g.start(), 2)
        dead = g.slots[0].actor
        ray.kill(dead, no_restart=True)
        t0 = time.time()
        while g.restarts == 0:  # the learner's loop: feed and drain never block on the dead one
            assert time.time() - t0 < 60
            g.feed()
            g.drain(wait_s=0.2)
        assert g.restarts == 1 and g.slots[0].actor is not dead
        assert any("gatherer 0 died" in m and "replaced" in m for m in messages), messages
        before = [s.returned for s in g.slots]
        got += gather(g, 4)
        t0 = time.time()
        while g.slots[0].returned == 0:
            assert time.time() - t0 < 120
            got += gather(g, 1)
        assert g.slots[1].returned > before[1] and g.slots[0].returned > 0
        # No new weights came: every episode, the replacement's too, is of the version they started at.
        assert {e.policy_version for e, _ in got} == {5}
    finally:
        g.stop()


def test_a_gatherer_that_cannot_start_stops_the_run_with_its_error(local_ray, character: Character,
                                                                   reference: Reference):
    messages: list[str] = []
    g, _ = make_gatherers(character, reference, messages, count=1, targets="bogus")  # its Gym refuses to build
    try:
        g.start()
        with pytest.raises(SupertrackError, match="gatherer 0 died 3 times in a row.*bogus"):
            gather(g, 1, timeout_s=120)
        assert g.restarts == 2
    finally:
        g.stop()


def test_gatherers_need_a_character_each():
    from supertrack.learn.gatherers import Gatherers

    cfg = tiny_config()
    with pytest.raises(SupertrackError, match="more than the gym's 8 characters"):
        Gatherers(None, None, cfg.gym, GathererConfig(count=9), None, zero=True, sigma=0.1)


def test_a_trainer_with_two_gatherers_trains_and_logs_the_lag(local_ray, character: Character,
                                                              reference: Reference, tmp_path: Path):
    cfg = tiny_config()
    cfg.gatherers.count, cfg.log_every_s, cfg.gym.compile = 2, 0.0, False
    messages: list[str] = []
    tr = Trainer(cfg, character, reference, tmp_path, progress=messages.append)
    assert tr.gym is None
    result = tr.run(iterations=40)
    assert result["iterations"] == 40 and result["samples"] > 0 and tr.buffer.size >= cfg.min_buffer_frames
    rows = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    last = rows[-1]
    assert last["gatherers/count"] == 2 and last["gatherers/restarts"] == 0
    assert 0 <= last["gym/policy_lag_it"] <= 40
    assert all(torch.isfinite(torch.tensor(r["world_model/pos"])) for r in rows)


def test_a_pull_back_before_the_next_feed_is_followed_by_another_at_once(local_ray, character: Character,
                                                                        reference: Reference):
    """A throttled gatherer as fast as the learner pulls every iteration, not every other one."""
    g, _ = make_gatherers(character, reference, [], count=1)
    try:
        g.start()
        first = g.slots[0].pending
        ray.wait([first], timeout=120)
        g.feed()  # takes the finished pull in and sends the next in the same call
        slot = g.slots[0]
        assert slot.returned == 1 and slot.pending is not None and slot.pending != first
        assert g.samples == 32  # one pull of 4 steps of its 8 characters, taken in
    finally:
        g.stop()
