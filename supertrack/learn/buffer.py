"""The cyclic buffer of (S, K, T) frames that the gym fills and the learner samples windows from."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from supertrack.sim.shard import Episode
from supertrack.state import BodyState, FrameLayout


@dataclass
class Window:
    """A batch of windows of ``W`` consecutive frames, each inside one episode.

    ``sim``, ``kin``: body states ``[N, W, B, ...]``; ``target_rot [N, W, J, 4]``,
    ``target_vel [N, W, J, 3]``: the PD targets applied from frame ``i`` to ``i + 1``.
    """

    sim: BodyState
    kin: BodyState
    target_rot: Tensor
    target_vel: Tensor

    def to(self, device: torch.device) -> Window:
        if device.type == "cpu":
            return self
        move = lambda t: t.to(device, non_blocking=True)  # noqa: E731
        return Window(self.sim.map(move), self.kin.map(move), move(self.target_rot), move(self.target_vel))


class Buffer:
    """Frames of finished episodes in a ring of ``capacity`` frames (oldest overwritten first).

    Frames are stored packed, one row each (:class:`~supertrack.state.FrameLayout`), so adding an
    episode is one copy (two where it wraps round the ring). Every frame carries the id of its
    episode and its index in it; a window is valid when its first and last rows carry the same id
    and indices ``W - 1`` apart, so sampled windows never cross an episode boundary nor wrap around
    the ring.
    """

    def __init__(self, capacity: int, bodies: int, joints: int, seed: int = 0):
        if capacity < 2:
            raise ValueError("buffer capacity must be at least 2 frames")
        self.capacity = capacity
        self.layout = FrameLayout(bodies, joints)
        self.rows = torch.zeros(capacity, self.layout.width)
        self.episode = torch.full((capacity,), -1, dtype=torch.long)
        self.frame = torch.zeros(capacity, dtype=torch.long)  # index of each row within its episode
        self.stamp = torch.zeros(capacity, dtype=torch.long)  # the learner's iteration when each row came in
        self.head = 0  # next frame to write
        self.size = 0  # frames holding data
        self.episodes_added = 0
        self.frames_added = 0
        self.gen = torch.Generator().manual_seed(seed)

    @property
    def sim(self) -> Tensor:
        """A view of the stored simulated states, ``[capacity, B, 13]`` (flat)."""
        return self.layout.split(self.rows)[0]

    def add(self, episode: Episode, stamp: int = 0) -> None:
        """Append one episode's frames (an episode longer than the ring keeps its last frames);
        ``stamp`` (the learner's iteration) dates them for :meth:`age`."""
        if episode.layout != self.layout:
            raise ValueError(f"episode frames {episode.layout} do not fit this buffer's {self.layout}")
        length = episode.length
        n = min(length, self.capacity)
        src = episode.rows[length - n :]
        first = min(n, self.capacity - self.head)  # rows before the ring's end, the rest from row 0
        for dst, part, frames in ((slice(self.head, self.head + first), src[:first], (length - n, length - n + first)),
                                  (slice(0, n - first), src[first:], (length - n + first, length))):
            self.rows[dst] = part
            self.episode[dst] = self.episodes_added
            self.frame[dst] = torch.arange(*frames)
            self.stamp[dst] = stamp
        self.episodes_added += 1
        self.frames_added += n
        self.head = (self.head + n) % self.capacity
        self.size = min(self.capacity, self.size + n)

    def can_sample(self, window: int, newest: int | None = None) -> bool:
        """Whether at least one full window lies inside one stored episode (among the ``newest``
        frames written, if given)."""
        return bool(self._valid_starts(window, newest).any()) if self.size >= window else False

    def _valid_starts(self, window: int, newest: int | None = None) -> Tensor:
        end = (torch.arange(self.capacity) + window - 1) % self.capacity
        same = (self.episode >= 0) & (self.episode == self.episode[end])
        valid = same & (self.frame[end] - self.frame == window - 1)
        if newest is not None:  # rows written among the last ``newest``: behind the head, within reach
            behind = (self.head - torch.arange(self.capacity) - 1) % self.capacity  # 0 for the last row written
            valid &= behind < min(newest, self.size)
        return valid

    def age(self, now: int) -> tuple[float, float] | None:
        """Mean and largest age of the stored frames, in iterations before ``now`` (None if empty)."""
        if self.size == 0:
            return None
        ages = (now - self.stamp[self.episode >= 0]).float()
        return float(ages.mean()), float(ages.max())

    def sample(self, batch: int, window: int, newest: int | None = None,
               generator: torch.Generator | None = None) -> Window:
        """``batch`` windows of ``window`` frames, starts uniform over the valid ones (those among the
        ``newest`` frames written, if given), drawn with ``generator`` (the buffer's own by default)."""
        valid = torch.nonzero(self._valid_starts(window, newest)).flatten()
        if valid.numel() == 0:
            raise RuntimeError(f"no episode in the buffer holds a window of {window} frames yet")
        starts = valid[torch.randint(valid.numel(), (batch,), generator=generator or self.gen)]
        rows = (starts[:, None] + torch.arange(window)) % self.capacity  # [N, W]
        sim, kin, target_rot, target_vel = self.layout.split(self.rows[rows])
        return Window(sim=BodyState.from_flat(sim), kin=BodyState.from_flat(kin), target_rot=target_rot,
                      target_vel=target_vel)

    def state_dict(self) -> dict:
        return {"rows": self.rows, "episode": self.episode, "frame": self.frame, "stamp": self.stamp,
                "head": self.head, "size": self.size, "episodes_added": self.episodes_added,
                "frames_added": self.frames_added, "gen": self.gen.get_state()}

    def load_state_dict(self, state: dict) -> None:
        self.rows.copy_(state["rows"])
        self.episode.copy_(state["episode"])
        self.frame.copy_(state["frame"])
        if "stamp" in state:  # older buffers carried no stamps
            self.stamp.copy_(state["stamp"])
        self.head, self.size = int(state["head"]), int(state["size"])
        self.episodes_added, self.frames_added = int(state["episodes_added"]), int(state["frames_added"])
        self.gen.set_state(state["gen"])
