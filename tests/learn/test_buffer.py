"""Tests of the cyclic episode buffer: windows inside one episode, ring overwrite, state round trip."""

from __future__ import annotations

import io

import pytest
import torch

from supertrack.learn.buffer import Buffer
from supertrack.sim.shard import Episode
from supertrack.state import BodyState, FrameLayout

B, J = 3, 2  # bodies, joints


def episode(eid: int, length: int) -> Episode:
    """An episode whose every frame carries its id (pos x) and its frame number (pos y) in all fields."""
    flat = torch.zeros(length, B, 13)
    flat[..., 0] = eid
    flat[..., 1] = torch.arange(length, dtype=torch.float32)[:, None]
    sim = BodyState.from_flat(flat)
    kin = BodyState.from_flat(flat + 1000.0)
    rot = torch.zeros(length, J, 4)
    rot[..., 0] = eid
    rot[..., 1] = torch.arange(length, dtype=torch.float32)[:, None]
    vel = torch.zeros(length, J, 3)
    vel[..., 0] = eid
    return Episode.pack(sim, kin, rot, vel, clip=0, fell=False)


def check_windows(buf: Buffer, batch: int, window: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Sample and assert that every window is one episode's consecutive frames; returns ``(ids, first frames)``."""
    w = buf.sample(batch, window)
    assert w.sim.pos.shape == (batch, window, B, 3) and w.sim.rot.shape == (batch, window, B, 4)
    assert w.target_rot.shape == (batch, window, J, 4) and w.target_vel.shape == (batch, window, J, 3)
    ids, frames = w.sim.pos[:, :, 0, 0], w.sim.pos[:, :, 0, 1]  # [N, W]
    assert torch.equal(ids, ids[:, :1].expand_as(ids)), "a window crosses an episode boundary"
    steps = frames[:, 1:] - frames[:, :-1]
    assert torch.equal(steps, torch.ones_like(steps)), "a window's frames are not consecutive"
    # All fields come from the same rows.
    assert torch.equal(w.kin.pos, w.sim.pos + 1000.0)
    assert torch.equal(w.target_rot[..., 0, 0], ids) and torch.equal(w.target_rot[..., 0, 1], frames)
    assert torch.equal(w.target_vel[..., 0, 0], ids)
    return ids[:, 0], frames[:, 0]


def test_windows_never_cross_episode_boundaries():
    """Every sampled window lies inside one episode and covers consecutive frames of it, also after wrapping."""
    buf = Buffer(capacity=50, bodies=B, joints=J, seed=0)
    # 67 frames in a 50-frame ring. Rows: ep 0 at 0-6, ep 1 at 7-26, ep 2 at 27-31, ep 3 at 32-49 and 0-1
    # (across the ring's end), ep 4 at 2-10, ep 5 at 11-16: ep 0 and ep 1's frames 0-9 are overwritten.
    lengths = [7, 20, 5, 20, 9, 6]
    for eid, n in enumerate(lengths):
        buf.add(episode(eid, n))
        if buf.can_sample(6):
            check_windows(buf, 256, 6)
    ids, first = check_windows(buf, 4096, 6)
    assert set(ids.tolist()) == {1.0, 3.0, 4.0, 5.0}  # ep 2 (5 frames) holds no window, ep 0 is gone
    assert float(first[ids == 1].min()) == 10.0  # ep 1's first surviving frame
    assert float(first[ids == 3].max()) == 14.0  # windows across the ring's end are fine


def test_every_valid_start_is_sampled():
    """Window starts are spread over every valid start: a 10-frame episode holds exactly 5 windows of 6."""
    buf = Buffer(capacity=40, bodies=B, joints=J, seed=1)
    buf.add(episode(0, 10))
    buf.add(episode(1, 3))
    _, first = check_windows(buf, 500, 6)
    assert set(first.tolist()) == {0.0, 1.0, 2.0, 3.0, 4.0}


def test_ring_overwrite_keeps_capacity():
    """After 68 frames into a 50-frame ring, size is 50, head is 68 mod 50, and the newest frames are kept."""
    buf = Buffer(capacity=50, bodies=B, joints=J)
    for eid, n in enumerate([7, 12, 5, 20, 9, 15]):
        buf.add(episode(eid, n))
    assert buf.size == 50 and buf.capacity == 50 and buf.sim.shape[0] == 50
    assert buf.head == 68 % 50 and buf.frames_added == 68 and buf.episodes_added == 6
    # The oldest surviving row (at head) is episode 1's last frame, 11 (18 overwritten: 7 of ep 0, 11 of ep 1).
    assert buf.episode[buf.head] == 1 and float(buf.sim[buf.head, 0, 1]) == 11.0
    assert buf.episode[(buf.head - 1) % 50] == 5  # the newest


def test_episode_longer_than_ring_keeps_its_last_frames():
    """An episode of 25 frames in a 10-frame ring keeps frames 15..24."""
    buf = Buffer(capacity=10, bodies=B, joints=J)
    buf.add(episode(0, 25))
    assert buf.size == 10 and buf.frames_added == 10
    assert sorted(buf.sim[:, 0, 1].tolist()) == [float(f) for f in range(15, 25)]


def test_cannot_sample_when_episodes_are_shorter_than_the_window():
    """can_sample is false (and sample raises) until some episode holds a whole window."""
    buf = Buffer(capacity=100, bodies=B, joints=J)
    assert not buf.can_sample(8)
    for eid in range(5):
        buf.add(episode(eid, 7))
    assert buf.size == 35 and not buf.can_sample(8) and buf.can_sample(7)
    with pytest.raises(RuntimeError, match="window of 8"):
        buf.sample(4, 8)
    buf.add(episode(5, 8))
    assert buf.can_sample(8)
    ids, _ = check_windows(buf, 64, 8)
    assert set(ids.tolist()) == {5.0}


def test_capacity_below_two_is_refused():
    """A ring of fewer than two frames is a ValueError."""
    with pytest.raises(ValueError, match="at least 2"):
        Buffer(capacity=1, bodies=B, joints=J)



def test_windows_do_not_wrap_through_unfilled_rows():
    """An 8-frame episode in a 10-frame ring holds 3 windows of 6 (starts 0..2), none wrapping round the ring."""
    buf = Buffer(capacity=10, bodies=B, joints=J)
    buf.add(episode(0, 8))
    assert buf._valid_starts(6).nonzero().flatten().tolist() == [0, 1, 2]
    check_windows(buf, 256, 6)


def test_state_dict_round_trip():
    """A buffer saved with torch.save and loaded into a fresh one holds the same frames and samples the same windows."""
    buf = Buffer(capacity=30, bodies=B, joints=J, seed=7)
    for eid, n in enumerate([9, 14, 11]):
        buf.add(episode(eid, n))
    blob = io.BytesIO()
    torch.save(buf.state_dict(), blob)
    blob.seek(0)
    other = Buffer(capacity=30, bodies=B, joints=J, seed=123)
    other.load_state_dict(torch.load(blob))
    for key in ("rows", "episode", "frame"):  # rows: S, K and the targets, packed
        assert torch.equal(getattr(other, key), getattr(buf, key))
    assert (other.head, other.size, other.episodes_added, other.frames_added) == (
        buf.head, buf.size, buf.episodes_added, buf.frames_added)
    a, b = buf.sample(16, 5), other.sample(16, 5)
    assert torch.equal(a.sim.flat(), b.sim.flat()) and torch.equal(a.target_rot, b.target_rot)
    # And it goes on the same way: the next episode lands in the same rows.
    buf.add(episode(3, 6))
    other.add(episode(3, 6))
    assert torch.equal(other.episode, buf.episode) and other.head == buf.head


def test_episode_of_another_character_is_refused():
    """An episode whose frames have another number of bodies or joints is a ValueError, naming both layouts."""
    buf = Buffer(capacity=30, bodies=B, joints=J)
    other = Episode.pack(BodyState.from_flat(torch.zeros(4, B + 1, 13)), BodyState.from_flat(torch.zeros(4, B + 1, 13)),
                         torch.zeros(4, J + 1, 4), torch.zeros(4, J + 1, 3), clip=0, fell=False)
    with pytest.raises(ValueError, match="do not fit"):
        buf.add(other)
    assert buf.size == 0


def test_frames_pack_into_one_row_and_split_back():
    """FrameLayout.pack puts S, K and the targets side by side; split gives the same values back as views."""
    layout = FrameLayout(B, J)
    sim, kin = (BodyState.from_flat(torch.randn(5, B, 13)) for _ in range(2))
    rot, vel = torch.randn(5, J, 4), torch.randn(5, J, 3)
    rows = layout.pack(sim, kin, rot, vel)
    assert rows.shape == (5, layout.width) and layout.width == 26 * B + 7 * J
    s, k, r, v = layout.split(rows)
    assert torch.equal(s, sim.flat()) and torch.equal(k, kin.flat()) and torch.equal(r, rot) and torch.equal(v, vel)
    assert torch.equal(rows[:, 26 * B :], torch.cat((rot.flatten(-2), vel.flatten(-2)), -1))
    r[0, 0, 0] = 123.0  # a view: writes reach the row
    assert rows[0, 2 * 13 * B] == 123.0


def test_newest_windows_come_from_the_last_frames_written_also_across_the_ring():
    """sample(newest=n) draws windows that start among the n frames written last, wrapping round the ring."""
    buf = Buffer(capacity=50, bodies=B, joints=J, seed=0)
    for eid in range(5):
        buf.add(episode(eid, 12))  # 60 frames into a ring of 50: episode 4 fills rows 48, 49 and 0-9
    ids, frames = check_windows(buf, 200, 4)
    assert set(ids.tolist()) > {3.0, 4.0}
    ids, frames = check_windows_newest(buf, 200, 4, newest=12)
    assert set(ids.tolist()) == {4.0} and set(frames.tolist()) == set(range(9))  # starts 0-8, across the wrap
    assert not buf.can_sample(13, newest=12) and buf.can_sample(12, newest=12)


def check_windows_newest(buf: Buffer, batch: int, window: int, newest: int) -> tuple[torch.Tensor, torch.Tensor]:
    w = buf.sample(batch, window, newest=newest)
    return w.sim.pos[:, 0, 0, 0], w.sim.pos[:, 0, 0, 1]


def test_age_counts_iterations_since_each_stored_frame_came_in():
    """Frames are stamped with the learner's iteration; age is the mean and largest of now - stamp over stored
    frames, overwritten frames no longer count, and the stamps survive a state round trip."""
    buf = Buffer(capacity=30, bodies=B, joints=J)
    assert buf.age(5) is None
    buf.add(episode(0, 10), stamp=1)
    buf.add(episode(1, 20), stamp=4)
    assert buf.age(10) == (pytest.approx((10 * 9 + 20 * 6) / 30), 9.0)
    buf.add(episode(2, 10), stamp=8)  # overwrites episode 0
    assert buf.age(10) == (pytest.approx((20 * 6 + 10 * 2) / 30), 6.0)
    again = Buffer(capacity=30, bodies=B, joints=J)
    again.load_state_dict(buf.state_dict())
    assert again.age(10) == buf.age(10)
