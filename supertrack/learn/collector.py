"""The gym gathering episodes with a copy of the policy: on its own thread while the networks train,
or (``inline``) in the learner's own thread, one :meth:`Collector.pull` between training steps.
The learner does not tell the two apart: it calls :meth:`Collector.feed` once an iteration and
:meth:`Collector.drain` for what finished.

The learner hands over new weights with :meth:`Collector.update_policy`; the gym only reads its
own copy, under a lock, so it never sees half-copied weights. Finished episodes go into a queue
that the learner drains into the buffer at each iteration.

Inline, nothing runs beside the learner, so the learner's tensor maths can take every core
(``learner_threads``) and the gym's physics every core in its turn; on its own thread the gym and
a multi-threaded learner fight over the cores (OpenMP teams spin while the other thread holds a
core), which was 4x slower on 2 cores.
"""

from __future__ import annotations

import copy
import queue
import threading

import torch

from supertrack.learn.networks import Policy
from supertrack.sim.gym import Gym
from supertrack.sim.shard import Episode
from supertrack.state import BodyState


class Collector:
    """Runs ``gym`` with a noisy copy of ``policy`` (``None``: the zero policy) until stopped."""

    def __init__(self, gym: Gym, policy: Policy | None, sigma: float, keep_fraction: float = 1.0,
                 seed: int = 0, steps_per_pull: int = 4, throttled: bool = False, inline: bool = False,
                 version: int = 0):
        self.gym = gym
        self.inline = inline  # pulls in the caller's thread (feed), no thread of its own (start is a no-op)
        self.sigma = sigma
        self.keep_fraction = keep_fraction
        self.steps_per_pull = steps_per_pull
        self.policy = copy.deepcopy(policy).cpu().eval() if policy is not None else None
        self.lock = threading.Lock()
        self.episodes: queue.Queue[tuple[Episode, bool]] = queue.Queue()  # (episode, kept)
        self.gen = torch.Generator().manual_seed(seed)
        self.samples = 0  # 60 Hz steps of one character, all of them
        self.policy_version = version  # the learner iteration whose weights ``policy`` holds (resumed: its iteration)
        self._stop = threading.Event()
        # With ``throttled``, each gym pull waits for a credit from the learner (``allow``), which
        # fixes the ratio of gathered samples to training iterations and leaves the CPU to learning.
        self.throttled = throttled
        self._credits = threading.Semaphore(0)
        self._thread = threading.Thread(target=self._run, name="gym", daemon=True)
        self.error: BaseException | None = None

    def act(self, sim: BodyState, kin_next: BodyState) -> torch.Tensor:
        """The gym's policy: the current copy's offsets plus exploration noise."""
        if self.policy is None:
            return torch.zeros(sim.pos.shape[0], sim.pos.shape[1] - 1, 3)
        with self.lock:
            o = self.policy(sim, kin_next)
        return o + self.sigma * torch.randn(o.shape, generator=self.gen)

    def update_policy(self, policy: Policy, version: int) -> None:
        """Copy the learner's weights into the gym's policy."""
        self.load_weights(cpu_weights(policy), version, policy)

    def load_weights(self, state: dict, version: int, template: Policy) -> None:
        """Load the weights ``state`` (of the learner's policy after ``version`` updates) into the gym's
        policy; the first time, the gym's policy is made a copy of ``template`` (it ran the zero policy)."""
        with self.lock:
            if self.policy is None:
                self.policy = copy.deepcopy(template).cpu().eval()
            self.policy.load_state_dict(state)
            self.policy_version = version

    def allow(self, pulls: int = 1) -> None:
        """Let a throttled gym take ``pulls`` more pulls of ``steps_per_pull`` steps."""
        for _ in range(pulls):
            self._credits.release()

    def unthrottle(self) -> None:
        self.throttled = False
        self._credits.release()

    def start(self) -> Collector:
        """Start the gym's thread (inline: nothing to start)."""
        if not self.inline:
            self._thread.start()
        return self

    def feed(self) -> None:
        """One iteration's worth of gathering: inline, the pull now, in the caller's thread; on the
        gym's thread, one more pull for a throttled gym (a free-running one needs nothing)."""
        if self.inline:
            self.pull()
        elif self.throttled:
            self.allow()

    def pull(self) -> None:
        """One pull of ``steps_per_pull`` gym steps in the caller's thread (the inline mode; not
        beside a started thread)."""
        if self._thread.is_alive():
            raise RuntimeError("Collector.pull() while the gym thread runs: use one or the other")
        with torch.no_grad():
            self._pull()

    def _pull(self) -> None:
        for ep in self.gym.step(self.act, steps=self.steps_per_pull):
            ep.policy_version = self.policy_version  # of its last frames' policy
            self.episodes.put((ep, self._keep()))
        self.samples += self.steps_per_pull * self.gym.num_characters

    def stop(self) -> None:
        self._stop.set()
        self._credits.release()
        if self._thread.is_alive():
            self._thread.join(timeout=30)

    def _run(self) -> None:
        try:
            with torch.no_grad():
                while not self._stop.is_set():
                    if self.throttled:
                        self._credits.acquire()
                        if self._stop.is_set():
                            break
                    self._pull()
        except BaseException as e:  # surfaced to the learner by drain()
            self.error = e

    def _keep(self) -> bool:
        return self.keep_fraction >= 1.0 or float(torch.rand((), generator=self.gen)) < self.keep_fraction

    def drain(self, wait_s: float = 0.0) -> list[tuple[Episode, bool]]:
        """Every episode finished since the last call, with whether it is kept for the buffer
        (raises if the gym thread died). ``wait_s``: on the gym's thread, wait up to this long for
        the first one (for a learner with nothing else to do); inline there is nothing to wait for."""
        if self.error is not None:
            raise RuntimeError(f"the gym thread stopped: {self.error!r}") from self.error
        out = []
        if wait_s > 0 and not self.inline:
            try:
                out.append(self.episodes.get(timeout=wait_s))
            except queue.Empty:
                return out
        while True:
            try:
                out.append(self.episodes.get_nowait())
            except queue.Empty:
                return out

    def stats(self) -> dict[str, float]:
        """For the log: with starts before falls (``gym.fall_starts``), the largest share of the gym's
        remembered falls that one clip holds, ``gym/fall_memory_top_share`` (near 1, one clip's falls
        decide where those starts go)."""
        clips = torch.cat([s.falls.clips() for s in self.gym.shards])
        if not clips.numel():
            return {}
        return {"gym/fall_memory_top_share": float(torch.bincount(clips).max()) / clips.numel()}


def cpu_weights(policy: Policy) -> dict:
    """A copy of ``policy``'s weights (normalisers included) on the CPU, for a gym's copy of it."""
    return {k: v.detach().to("cpu", copy=True) for k, v in policy.state_dict().items()}
