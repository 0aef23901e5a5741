"""Tests of the gym thread: it gathers episodes, takes the learner's weights as a copy, obeys its throttle, stops."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator

import pytest
import torch

from supertrack.character.character import Character
from supertrack.character.reference import Reference
from supertrack.learn.collector import Collector
from supertrack.learn.features import fit_stats
from supertrack.learn.networks import NetConfig, Policy
from supertrack.sim.gym import Gym
from supertrack.sim.shard import Episode
from supertrack.sim.step import GymConfig

N = 8  # characters


@pytest.fixture
def gym(character: Character, reference: Reference) -> Iterator[Gym]:
    """A one-thread gym of 8 characters, closed afterwards."""
    g = Gym(character, reference, GymConfig(characters=N, threads=1))
    yield g
    g.close()


def make_policy(character: Character, reference: Reference, seed: int = 0) -> Policy:
    """A small random policy for the synthetic character."""
    torch.manual_seed(seed)
    stats = fit_stats(reference, character)
    return Policy(character.num_bodies, character.num_joints, NetConfig(2, 32), stats.state,
                  character.hinge_axes[1:], character.hinge_mask)


def wait_for(cond: Callable[[], bool], timeout: float = 20.0) -> bool:
    """Poll ``cond`` every 10 ms until it holds or ``timeout`` seconds pass."""
    end = time.time() + timeout
    while time.time() < end:
        if cond():
            return True
        time.sleep(0.01)
    return cond()


def test_collector_thread_gathers_episodes(gym: Gym, character: Character, reference: Reference):
    """A started collector fills its queue with finished episodes from the gym thread while the caller waits."""
    col = Collector(gym, make_policy(character, reference), sigma=0.1, steps_per_pull=4).start()
    got: list[tuple[Episode, bool]] = []
    try:
        assert wait_for(lambda: bool(got.extend(col.drain()) or got))
    finally:
        col.stop()
    assert not col._thread.is_alive() and col.error is None
    assert col.samples > 0 and col.samples % (4 * N) == 0
    for ep, kept in got:
        assert kept and ep.length >= 2 and ep.sim.pos.shape[1:] == (character.num_bodies, 3)
        assert ep.target_rot.shape == (ep.length, character.num_joints, 4)


def test_update_policy_copies_the_weights(gym: Gym, character: Character, reference: Reference):
    """update_policy gives the gym a copy equal to the learner's policy, a different object that later learner
    updates do not reach until the next update_policy."""
    learner = make_policy(character, reference)
    col = Collector(gym, None, sigma=0.0)
    sim = reference.lookup(torch.zeros(3, dtype=torch.long), torch.tensor([0, 10, 20])).kin
    assert not col.act(sim, sim).any()  # no policy yet: zero offsets
    col.update_policy(learner, 3)
    assert col.policy is not None and col.policy is not learner and col.policy_version == 3
    for (k, a), b in zip(learner.state_dict().items(), col.policy.state_dict().values(), strict=True):
        assert torch.equal(a, b), k
        assert a.data_ptr() != b.data_ptr(), k
    with torch.no_grad():
        assert torch.allclose(col.act(sim, sim), learner(sim, sim))  # sigma 0: the policy's own offsets
        for p in learner.parameters():
            p.add_(0.5)
    assert not torch.equal(next(col.policy.parameters()), next(learner.parameters()))
    col.update_policy(learner, 4)
    assert col.policy_version == 4
    assert all(torch.equal(a, b) for a, b in zip(learner.state_dict().values(), col.policy.state_dict().values(),
                                                 strict=True))
    # A policy given at construction is copied too.
    assert Collector(gym, learner, sigma=0.1).policy is not learner


def test_throttled_collector_steps_only_on_credit(gym: Gym):
    """A throttled collector takes no step until a credit, then exactly steps_per_pull steps per credit (feed()
    gives one, allow(k) k); stop() ends the thread even while it waits for a credit."""
    col = Collector(gym, None, sigma=0.1, steps_per_pull=2, throttled=True).start()
    try:
        time.sleep(0.3)
        assert col.samples == 0
        col.feed()
        assert wait_for(lambda: col.samples == 2 * N)
        time.sleep(0.3)
        assert col.samples == 2 * N
        col.allow(2)
        assert wait_for(lambda: col.samples == 6 * N)
        time.sleep(0.3)
        assert col.samples == 6 * N
    finally:
        col.stop()
    assert not col._thread.is_alive() and col.error is None


def test_inline_pulls_step_the_gym_in_the_callers_thread(gym: Gym, character: Character, reference: Reference):
    """Without start(), each pull() takes exactly steps_per_pull gym steps in the caller's thread and queues the
    episodes that finished; pull() beside a running gym thread is refused."""
    col = Collector(gym, make_policy(character, reference), sigma=0.1, steps_per_pull=3)
    got: list[tuple[Episode, bool]] = []
    pulls = 0
    while not got and pulls < 400:
        col.pull()
        pulls += 1
        assert col.samples == 3 * N * pulls
        got += col.drain()
    assert got and all(kept and ep.length >= 2 for ep, kept in got)
    assert not col._thread.is_alive()
    col.stop()  # never started: stop() returns at once
    threaded = Collector(gym, None, sigma=0.1, steps_per_pull=1, throttled=True).start()
    try:
        with pytest.raises(RuntimeError, match="gym thread"):
            threaded.pull()
    finally:
        threaded.stop()


def test_feed_is_one_pull_inline(gym: Gym, character: Character, reference: Reference):
    """feed(): an inline collector (whose start() starts nothing) takes its pull now (on the gym's thread it
    gives a credit: test_throttled_collector_steps_only_on_credit)."""
    inline = Collector(gym, make_policy(character, reference), sigma=0.1, steps_per_pull=3, inline=True).start()
    assert not inline._thread.is_alive()
    inline.feed()
    inline.feed()
    assert inline.samples == 2 * 3 * N
    t0 = time.time()
    inline.drain(wait_s=5.0)  # inline: nothing to wait for, so it returns at once
    assert time.time() - t0 < 4.0  # well under the 5 s a threaded gym would wait
    inline.stop()


def test_the_log_says_how_much_of_the_fall_memory_one_clip_holds(gym: Gym):
    """gym/fall_memory_top_share: the largest share of the remembered falls on one clip, over the gym's shards
    (clips 0, 0, 0, 1: 0.75); nothing while no fall is remembered (no starts before falls, or none yet)."""
    collector = Collector(gym, None, sigma=0.1, inline=True)
    assert collector.stats() == {}
    gym.shards[0].falls.add(torch.tensor([0, 0, 1]), torch.tensor([10, 11, 12]))
    gym.shards[-1].falls.add(torch.tensor([0]), torch.tensor([13]))
    assert collector.stats() == {"gym/fall_memory_top_share": 0.75}
