"""Gatherers on Ray: the gym in ``count`` other processes (on this machine or a Ray cluster), each
a :class:`GymWorker` actor with a gym of its own and its own copy of the policy, returning finished
episodes to the learner, which puts them into the buffer as it does the in-process gym's.

:class:`Gatherers` has :class:`~supertrack.learn.collector.Collector`'s interface (``start``,
``feed``, ``drain``, ``update_policy``, ``stop``, ``samples``), so the learner does not tell them
apart. The gym's characters are split between the gatherers (the same number in all as in-process).

- Each gatherer has at most one pull (``steps_per_pull`` control steps of its characters) in
  flight. A throttled run (``gym_steps_per_iteration > 0``) gives each idle gatherer one more pull
  per training iteration (``feed``), as the in-process gym takes one per iteration; a free-running
  one gets its next pull as soon as the last one is back. The learner never waits on a gatherer.
- Weights go out through Ray's object store: ``update_policy`` puts them there once, and a gatherer
  whose copy is older gets them with its next pull. Each episode carries the policy version that
  made its last frames (``Episode.policy_version``); the learner logs the lag.
- A gatherer that dies (its process killed, an exception in its gym) is logged and replaced by a
  new one (seeded afresh); what it had not returned is lost, nothing else. One whose replacements
  die before returning anything ``max_failures`` times in a row stops the run with its error.

Ray is imported only here, when a run asks for gatherers (``pip install -e ".[ray]"``).
"""

from __future__ import annotations

import copy
import dataclasses
import logging
import math
import os
import re
import time
from dataclasses import dataclass

import torch

from supertrack.character.character import Character
from supertrack.character.reference import Reference
from supertrack.errors import SupertrackError
from supertrack.learn.collector import Collector, cpu_weights
from supertrack.learn.config import GathererConfig
from supertrack.learn.networks import Policy
from supertrack.sim.gym import Gym
from supertrack.sim.shard import Episode
from supertrack.sim.step import GymConfig


def start_local_ray(cpus: int):
    """A Ray on this machine alone with ``cpus`` CPUs for actors, its workers at the learner's priority
    (Ray starts its workers at niceness 15 by default, which on a busy machine starves the gym)."""
    ray = import_ray()
    os.environ.setdefault("RAY_worker_niceness", "0")
    ray.init(num_cpus=cpus, include_dashboard=False, logging_level=logging.WARNING)
    return ray


def import_ray():
    """Ray, or a clear error naming the extra that installs it."""
    try:
        import ray
    except ImportError:
        raise SupertrackError('gatherers need Ray: pip install -e ".[ray]" (or pip install ray)') from None
    return ray


class GymWorker:
    """One gatherer (a Ray actor's class): a gym of ``gym_cfg.characters`` characters in its own
    process, its policy a noisy copy of the learner's (the zero policy until weights come, when
    ``zero``), stepped ``steps_per_pull`` control steps per :meth:`pull`."""

    def __init__(self, character: Character, reference: Reference, gym_cfg: GymConfig, policy: Policy, zero: bool,
                 sigma: float, keep_fraction: float, seed: int, steps_per_pull: int, version: int = 0):
        torch.set_num_threads(1)  # the gym's tensors are small: torch's threads would only compete with MuJoCo's
        self.template = policy
        self.gym = Gym(character, reference, gym_cfg)
        self.collector = Collector(self.gym, None if zero else policy, sigma, keep_fraction, seed=seed,
                                   steps_per_pull=steps_per_pull, inline=True, version=version)

    def pull(self, weights: dict | None, version: int) -> tuple[list[tuple[Episode, bool]], int]:
        """Load ``weights`` (of the learner's ``version``) if given, take one pull; the episodes that
        finished (each with whether it is kept) and the samples it took."""
        if weights is not None:
            self.collector.load_weights(weights, version, self.template)
        before = self.collector.samples
        self.collector.pull()
        return self.collector.drain(), self.collector.samples - before


@dataclass
class _Slot:
    """The learner's side of one gatherer."""

    actor: object
    seed: int
    version: int = -1  # the policy version its copy holds (-1: the one it started with)
    pending: object | None = None  # the ObjectRef of its pull in flight
    returned: int = 0  # pulls it has returned
    failures: int = 0  # its predecessors that died before returning a pull, in a row


class Gatherers:
    """``cfg.count`` :class:`GymWorker` actors on Ray standing in for the in-process gym; see the
    module docstring. ``policy``: the learner's (its module is the gatherers' template; with
    ``zero``, they run the zero policy until the first :meth:`update_policy`)."""

    def __init__(self, character: Character, reference: Reference, gym_cfg: GymConfig, cfg: GathererConfig,
                 policy: Policy, zero: bool, sigma: float, keep_fraction: float = 1.0, seed: int = 0,
                 steps_per_pull: int = 4, throttled: bool = False, version: int = 0, progress=print):
        if cfg.count < 1:
            raise SupertrackError(f"gatherers.count={cfg.count}: 1 or more (0 runs the gym in-process)")
        if gym_cfg.characters < cfg.count:
            raise SupertrackError(f"gatherers.count={cfg.count} is more than the gym's {gym_cfg.characters} "
                                  "characters: each gatherer needs one at least")
        self.ray = ray = import_ray()
        self.cfg = cfg
        self.progress = progress
        self.started_ray = not ray.is_initialized()
        if self.started_ray:
            t0 = time.time()
            if cfg.address:
                ray.init(address=cfg.address, logging_level=logging.WARNING)
            else:
                start_local_ray(max(1, math.ceil(cfg.count * cfg.cpus)))
            progress(f"ray: {'joined ' + cfg.address if cfg.address else 'started a local Ray'} in "
                     f"{time.time() - t0:.1f} s, {ray.cluster_resources().get('CPU', 0):g} CPUs")
        self.throttled = throttled
        self.inline = False
        self.samples = 0
        self.policy_version = version  # of ``policy`` (a resumed run's: its iteration)
        self.restarts = 0
        self._sizes = [gym_cfg.characters // cfg.count + (1 if i < gym_cfg.characters % cfg.count else 0)
                       for i in range(cfg.count)]
        self._character, self._reference = ray.put(character), ray.put(reference)  # sent once, to every actor
        self._gym_cfg = gym_cfg
        self._template = copy.deepcopy(policy).cpu().eval()
        self._zero = zero
        self._worker = {"sigma": sigma, "keep_fraction": keep_fraction, "steps_per_pull": steps_per_pull,
                        "version": version}
        self._seed = seed
        self._weights = None  # the ObjectRef of the newest weights (None: none put yet)
        self._back: list[tuple[Episode, bool]] = []  # episodes of pulls taken in, not yet drained
        self._actor_cls = ray.remote(num_cpus=cfg.cpus)(GymWorker)
        self.slots = [self._spawn(i, generation=0) for i in range(cfg.count)]

    def _spawn(self, i: int, generation: int) -> _Slot:
        """Gatherer ``i``'s actor (``generation``: how many it replaces; each is seeded afresh)."""
        seed = self._seed * 1000 + 97 * generation + i + 1
        gym_cfg = dataclasses.replace(self._gym_cfg, characters=self._sizes[i], threads=self.cfg.threads,
                                      seed=seed)
        actor = self._actor_cls.remote(self._character, self._reference, gym_cfg, self._template,
                                       self._zero, seed=seed, **self._worker)
        return _Slot(actor, seed)

    # -- the Collector's interface ---------------------------------------------------------------
    def start(self) -> Gatherers:
        """Every gatherer's first pull (its gym builds first: compiling, with ``gym.compile``)."""
        for slot in self.slots:
            self._submit(slot)
        return self

    def feed(self) -> None:
        """One iteration's worth of gathering: throttled, one more pull for each idle gatherer (the
        pulls back since the last call taken in first, so that a gatherer as fast as the learner pulls
        every iteration; free-running ones need nothing). Never waits."""
        self._poll(0.0)
        if self.throttled:
            for slot in self.slots:
                if slot.pending is None:
                    self._submit(slot)

    def update_policy(self, policy: Policy, version: int) -> None:
        """Put the learner's weights in the object store; each gatherer gets them with its next pull."""
        self._weights = self.ray.put(cpu_weights(policy))
        self.policy_version = version

    def drain(self, wait_s: float = 0.0) -> list[tuple[Episode, bool]]:
        """The episodes of every pull back since the last call (waiting up to ``wait_s`` for one if
        none is), each with whether it is kept."""
        if not self._back:
            self._poll(wait_s)
        out, self._back = self._back, []
        return out

    def _poll(self, wait_s: float) -> None:
        """Take in the pulls that are back (waiting up to ``wait_s`` for the first), their episodes
        kept for :meth:`drain`; a dead gatherer is replaced here."""
        pending = {slot.pending: slot for slot in self.slots if slot.pending is not None}
        if not pending:
            return
        ready, _ = self.ray.wait(list(pending), num_returns=len(pending), timeout=0)
        if not ready and wait_s > 0:
            ready, _ = self.ray.wait(list(pending), num_returns=1, timeout=wait_s)
        out = self._back
        for ref in ready:
            slot = pending[ref]
            slot.pending = None
            try:
                episodes, samples = self.ray.get(ref)
            except self.ray.exceptions.RayError as e:
                self._replace(slot, e)
                continue
            slot.returned += 1
            slot.failures = 0
            self.samples += samples
            out.extend(episodes)
            if not self.throttled:
                self._submit(slot)

    def stop(self) -> None:
        """End every gatherer (and the local Ray, if this started it)."""
        for slot in self.slots:
            self.ray.kill(slot.actor, no_restart=True)
        if self.started_ray:
            self.ray.shutdown()

    # -- inside ---------------------------------------------------------------------------------
    def _submit(self, slot: _Slot) -> None:
        fresh = self._weights is not None and slot.version != self.policy_version
        slot.pending = slot.actor.pull.remote(self._weights if fresh else None, self.policy_version)
        if fresh:
            slot.version = self.policy_version

    def _replace(self, slot: _Slot, error: BaseException) -> None:
        """A new actor in dead ``slot``'s place (or the run stopped, after ``max_failures`` in a row)."""
        i = self.slots.index(slot)
        failures = slot.failures + (1 if slot.returned == 0 else 0)
        why = _last_line(error)
        if failures >= self.cfg.max_failures:
            raise SupertrackError(f"gatherer {i} died {failures} times in a row before returning anything; the "
                                  f"last time: {why}") from error
        self.ray.kill(slot.actor, no_restart=True)
        self.restarts += 1
        new = self._spawn(i, generation=self.restarts)
        new.failures = failures
        self.slots[i] = new
        self.progress(f"gatherer {i} died ({type(error).__name__}: {why[:200]}); replaced "
                      f"({self.restarts} so far), its unfinished episodes lost")
        self._submit(new)

    def stats(self) -> dict[str, float]:
        """For the log: gatherers running and replaced so far."""
        return {"gatherers/count": float(len(self.slots)), "gatherers/restarts": float(self.restarts)}


def _last_line(error: BaseException) -> str:
    """What ended a gatherer, in a line: the last line of Ray's error (the exception its actor raised,
    after the traceback), colours removed."""
    lines = [line.strip() for line in re.sub(r"\x1b\[[0-9;]*m", "", str(error)).splitlines() if line.strip()]
    return lines[-1] if lines else type(error).__name__
