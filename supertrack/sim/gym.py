"""The gym: many characters tracking random clips in MuJoCo, in shards stepped on threads.

A :class:`~supertrack.sim.shard.GymShard` steps its characters in the calling thread (MuJoCo I/O,
recordings, resets; the step's maths is :mod:`supertrack.sim.step`). :class:`Gym` runs one shard
per thread: MuJoCo releases the GIL while it steps, so one shard's physics runs while another's
Python does its bookkeeping; shards take turns for their Python, and the last shard still stepping
runs its physics on all threads.
"""

from __future__ import annotations

import gc
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor, wait

import mujoco
import torch
from mujoco import rollout

from supertrack.character.character import Character
from supertrack.character.reference import Reference
from supertrack.sim.shard import Episode, GymShard, Tail
from supertrack.sim.step import GymConfig, Policy, zero_policy


class Gym:
    """``config.characters`` characters in ``config.threads`` shards, each stepped by its own thread
    (MuJoCo releases the GIL while it steps, so one shard's physics runs while another's Python
    does its bookkeeping). ``step(policy)`` steps all of them and returns the finished episodes;
    the shard still stepping when the others are done runs its physics on all threads (``Tail``).
    """

    def __init__(self, character: Character, reference: Reference, config: GymConfig | None = None):
        self.character = character
        self.ref = reference
        self.cfg = cfg = config or GymConfig()
        k = max(1, min(cfg.threads, cfg.characters))
        sizes = [cfg.characters // k + (1 if i < cfg.characters % k else 0) for i in range(k)]
        first = GymShard(character, reference, cfg, sizes[0], cfg.seed * 1000)
        self.shards = [first] + [GymShard(character, reference, cfg, n, cfg.seed * 1000 + i, first.lift, first.kin,
                                          first.maths) for i, n in enumerate(sizes[1:], start=1)]
        if cfg.compile:
            # Compile now, in this thread, not in the first steps (maybe beside other compiling threads).
            j = character.num_joints
            for shard in self.shards:
                n = len(shard.models)
                shard.maths.advance(*shard.coordinates(), shard.clip, shard.t, shard.kin_next, shard.slots.length)
                shard.maths.targets(torch.zeros(n, j, 3), shard._next, shard.sim, shard._kin_now)
            # The compiler leaves a great many long-lived objects behind; frozen, Python's full garbage
            # collections (every few seconds of stepping) no longer walk them.
            # Collected first, so that no garbage is frozen with them (freezing is for the process).
            gc.collect()
            gc.freeze()
        self.executor = ThreadPoolExecutor(max_workers=k) if k > 1 else None
        self.tail = Tail(rollout.Rollout(nthread=k), [mujoco.MjData(first.model) for _ in range(k)]) if k > 1 else None
        if k > 1:
            turns = threading.Lock()
            for shard in self.shards:
                shard.turns = turns
                shard.tail = self.tail

    @property
    def num_characters(self) -> int:
        return self.cfg.characters

    def step(self, policy: Policy = zero_policy, steps: int = 1,
             on_episode: Callable[[Episode], None] | None = None) -> list[Episode]:
        """``steps`` control steps of every character; the episodes that finished, shard by shard.

        Shards run freely through their ``steps`` (no lockstep), so that one shard's Python work
        overlaps another's physics. With ``on_episode``, each finished episode goes to it instead,
        as soon as it ends: called from the shards' threads, in their turns, so never two at once,
        without autograd, and its work (a buffer write, say) overlaps the other shards' physics too.
        If a shard fails (its policy or ``on_episode`` raises), the others finish their steps before
        the error is raised.
        """
        if self.executor is None:
            return _run_shard(self.shards[0], policy, steps, on_episode)
        self.tail.running = len(self.shards)
        futures = [self.executor.submit(_run_shard, s, policy, steps, on_episode) for s in self.shards]
        wait(futures)  # all of them, also when one fails: no shard is left running
        return [ep for f in futures for ep in f.result()]

    def close(self) -> None:
        if self.executor is not None:
            self.executor.shutdown(wait=True)
            self.tail.pool.close()


def _run_shard(shard: GymShard, policy: Policy, steps: int,
               on_episode: Callable[[Episode], None] | None = None) -> list[Episode]:
    try:
        return _steps(shard, policy, steps, on_episode)
    finally:
        if shard.tail is not None:
            with shard.tail.lock:
                shard.tail.running -= 1


def _steps(shard: GymShard, policy: Policy, steps: int, on_episode: Callable[[Episode], None] | None) -> list[Episode]:
    out: list[Episode] = []
    keep = out.append if on_episode is None else on_episode
    clock = shard.clock
    t0 = time.perf_counter()
    with torch.no_grad(), shard.exclusive():
        clock.waiting += time.perf_counter() - t0  # for the first turn
        for _ in range(steps):
            episodes = shard.step(policy)
            clock.physics += shard.last_physics[0]
            clock.waiting += shard.last_physics[1]
            clock.steps += 1
            for ep in episodes:
                keep(ep)
            now = time.perf_counter()
            clock.total += now - t0
            t0 = now
    return out
