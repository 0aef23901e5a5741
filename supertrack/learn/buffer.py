"""The cyclic buffer of (S, K, T) frames that the gym fills and the learner samples windows from."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from supertrack.sim.gym import Episode
from supertrack.state import BodyState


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

    Every frame carries the id of its episode and its index in it; a window is valid when its first
    and last rows carry the same id and indices ``W - 1`` apart, so sampled windows never cross an
    episode boundary nor wrap around the ring.
    """

    def __init__(self, capacity: int, bodies: int, joints: int, seed: int = 0):
        if capacity < 2:
            raise ValueError("buffer capacity must be at least 2 frames")
        self.capacity = capacity
        self.sim = torch.zeros(capacity, bodies, 13)
        self.kin = torch.zeros(capacity, bodies, 13)
        self.target_rot = torch.zeros(capacity, joints, 4)
        self.target_vel = torch.zeros(capacity, joints, 3)
        self.episode = torch.full((capacity,), -1, dtype=torch.long)
        self.frame = torch.zeros(capacity, dtype=torch.long)  # index of each row within its episode
        self.head = 0  # next frame to write
        self.size = 0  # frames holding data
        self.episodes_added = 0
        self.frames_added = 0
        self.gen = torch.Generator().manual_seed(seed)

    def add(self, episode: Episode) -> None:
        """Append one episode's frames (an episode longer than the ring keeps its last frames)."""
        n = min(episode.length, self.capacity)
        rows = (self.head + torch.arange(n)) % self.capacity
        self.sim[rows] = episode.sim.flat()[-n:]
        self.kin[rows] = episode.kin.flat()[-n:]
        self.target_rot[rows] = episode.target_rot[-n:]
        self.target_vel[rows] = episode.target_vel[-n:]
        self.episode[rows] = self.episodes_added
        self.frame[rows] = torch.arange(episode.length - n, episode.length)
        self.episodes_added += 1
        self.frames_added += n
        self.head = (self.head + n) % self.capacity
        self.size = min(self.capacity, self.size + n)

    def can_sample(self, window: int) -> bool:
        """Whether at least one full window lies inside one stored episode."""
        return bool(self._valid_starts(window).any()) if self.size >= window else False

    def _valid_starts(self, window: int) -> Tensor:
        end = (torch.arange(self.capacity) + window - 1) % self.capacity
        same = (self.episode >= 0) & (self.episode == self.episode[end])
        return same & (self.frame[end] - self.frame == window - 1)

    def sample(self, batch: int, window: int) -> Window:
        """``batch`` windows of ``window`` frames, starts uniform over the valid ones."""
        valid = torch.nonzero(self._valid_starts(window)).flatten()
        if valid.numel() == 0:
            raise RuntimeError(f"no episode in the buffer holds a window of {window} frames yet")
        starts = valid[torch.randint(valid.numel(), (batch,), generator=self.gen)]
        rows = (starts[:, None] + torch.arange(window)) % self.capacity  # [N, W]
        return Window(
            sim=BodyState.from_flat(self.sim[rows]),
            kin=BodyState.from_flat(self.kin[rows]),
            target_rot=self.target_rot[rows],
            target_vel=self.target_vel[rows],
        )

    def state_dict(self) -> dict:
        keys = ("sim", "kin", "target_rot", "target_vel", "episode", "frame")
        out = {k: getattr(self, k) for k in keys}
        out.update(head=self.head, size=self.size, episodes_added=self.episodes_added,
                   frames_added=self.frames_added, gen=self.gen.get_state())
        return out

    def load_state_dict(self, state: dict) -> None:
        for k in ("sim", "kin", "target_rot", "target_vel", "episode", "frame"):
            getattr(self, k).copy_(state[k])
        self.head, self.size = int(state["head"]), int(state["size"])
        self.episodes_added, self.frames_added = int(state["episodes_added"]), int(state["frames_added"])
        self.gen.set_state(state["gen"])
