"""Tests of the gym: episode lengths and ends, recordings, resets clear of the floor, determinism."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
import torch
from conftest import synthetic_clip

from supertrack.character.character import Character
from supertrack.character.reference import Reference, build_reference
from supertrack.errors import SupertrackError
from supertrack.math.targets import ALPHA, pd_targets
from supertrack.sim.gym import Gym
from supertrack.sim.shard import Episode
from supertrack.sim.step import START_POOL, GymConfig, zero_policy
from supertrack.state import BodyState

N = 8  # characters
THREADS = 2


@pytest.fixture(scope="module")
def cyclic_ref(character: Character) -> Reference:
    """One cycle of the synthetic walk (61 frames, cyclic): episodes never end at a clip's end."""
    return build_reference([synthetic_clip(frames=61, cyclic=True)], character)


@pytest.fixture(scope="module")
def once_ref(character: Character) -> Reference:
    """The 120-frame synthetic walk, not cyclic: episodes end at its last frame."""
    return build_reference([synthetic_clip(frames=120)], character)


def make_gym(character: Character, ref: Reference, **cfg) -> Gym:
    """A gym of 8 characters in 2 threads with config overrides (the caller closes it)."""
    return Gym(character, ref, GymConfig(characters=N, threads=THREADS, **cfg))


def run(gym: Gym, steps: int, policy=zero_policy) -> list[tuple[int, list[Episode]]]:
    """``(step number, episodes)`` for each step that finished episodes (steps counted from 1)."""
    out = []
    for k in range(1, steps + 1):
        eps = gym.step(policy)
        if eps:
            out.append((k, eps))
    return out


def place_all(gym: Gym, frame: int, clip: int = 0) -> None:
    """Put every character of every shard at ``(clip, frame)``."""
    for shard in gym.shards:
        n = len(shard.models)
        shard.place(torch.arange(n), torch.full((n,), clip), torch.full((n,), frame))


def lowest_point(model: mujoco.MjModel, data: mujoco.MjData) -> float:
    """Lowest z over the character's geoms, from box corners and capsule ends (independent of the gym's code)."""
    low = np.inf
    for g in np.nonzero(model.geom_bodyid > 0)[0]:
        mat, size, pos = data.geom_xmat[g].reshape(3, 3), model.geom_size[g], data.geom_xpos[g]
        kind = model.geom_type[g]
        if kind == mujoco.mjtGeom.mjGEOM_BOX:
            signs = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)])
            z = (pos + (signs * size) @ mat.T)[:, 2].min()
        elif kind == mujoco.mjtGeom.mjGEOM_CAPSULE:
            z = (pos + np.array([[0, 0, -size[1]], [0, 0, size[1]]]) @ mat.T)[:, 2].min() - size[0]
        else:
            z = pos[2] - size[0]
        low = min(low, float(z))
    return low


def test_characters_are_split_over_threads(character: Character, cyclic_ref: Reference):
    """Eight characters in three threads make shards of 3, 3 and 2; one thread needs no pool."""
    gym = Gym(character, cyclic_ref, GymConfig(characters=8, threads=3))
    assert [len(s.models) for s in gym.shards] == [3, 3, 2] and gym.num_characters == 8
    gym.close()
    single = Gym(character, cyclic_ref, GymConfig(characters=2, threads=1))
    assert len(single.shards) == 1 and single.executor is None
    assert len(single.step(steps=3)) == 0


def test_capped_episodes_have_max_frames_plus_one_recorded_frames(character: Character, cyclic_ref: Reference):
    """With max_frames = 20 (falls unchecked before 48), every episode ends at step 20 holding 21 frames:
    S_0..S_20 with the K and T of each step, the final frame closing it."""
    gym = make_gym(character, cyclic_ref, max_frames=20)
    done = run(gym, 40)
    gym.close()
    assert [k for k, _ in done] == [20, 40]
    for _, eps in done:
        assert len(eps) == N
        for ep in eps:
            assert ep.length == 21 and not ep.fell and ep.clip == 0
            assert ep.sim.pos.shape == (21, 19, 3) and ep.sim.rot.shape == (21, 19, 4)
            assert ep.kin.vel.shape == (21, 19, 3) and ep.kin.ang.shape == (21, 19, 3)
            assert ep.target_rot.shape == (21, 18, 4) and ep.target_vel.shape == (21, 18, 3)
            assert torch.equal(ep.target_rot[-1], ep.target_rot[-2])  # the last targets are never applied
            assert torch.isfinite(ep.sim.flat()).all()


def test_falls_end_episodes_only_after_min_frames(character: Character, cyclic_ref: Reference):
    """With a fall threshold every state exceeds (-1 m) and min_frames = 5, every episode is a 6-frame fall."""
    gym = make_gym(character, cyclic_ref, max_frames=20, min_frames=5, fall_height=-1.0)
    done = run(gym, 10)
    gym.close()
    assert [k for k, _ in done] == [5, 10]
    assert all(ep.length == 6 and ep.fell for _, eps in done for ep in eps)


def test_episode_ends_at_end_of_non_cyclic_clip(character: Character, once_ref: Reference):
    """Started at frame 110 of a 120-frame clip, an episode ends at frame 119: 10 frames, whose K are
    reference frames 110..119 and whose zero-offset targets are the next frames' joint rotations."""
    gym = make_gym(character, once_ref)
    place_all(gym, 110)
    done = run(gym, 9)
    gym.close()
    assert [k for k, _ in done] == [9] and len(done[0][1]) == N
    for ep in done[0][1]:
        assert ep.length == 10 and not ep.fell
        assert torch.allclose(ep.kin.pos, once_ref.state.pos[110:120])
        assert torch.allclose(ep.kin.rot, once_ref.state.rot[110:120])
        assert torch.allclose(ep.target_rot[:-1], once_ref.joint_rot[111:120], atol=1e-6)
        assert torch.allclose(ep.target_vel[:-1], once_ref.joint_vel[111:120])
        # S_0 is the (lifted) reference pose of frame 110.
        assert torch.allclose(ep.sim.rot[0].abs(), once_ref.state.rot[110].abs(), atol=1e-5)
        lift = float(gym.shards[0].lift[110])
        assert torch.allclose(ep.sim.pos[0] - torch.tensor([0.0, 0.0, lift]), once_ref.state.pos[110], atol=1e-5)


def test_policy_sees_state_and_next_reference_and_offsets_shape_targets(character: Character, once_ref: Reference):
    """The policy gets S_t and K_{t+1}; a constant offset o gives targets exp(alpha/2 o) (x) k_{t+1}."""
    seen: list[BodyState] = []

    def policy(sim: BodyState, kin_next: BodyState) -> torch.Tensor:
        seen.append(kin_next)
        return torch.full((sim.pos.shape[0], sim.pos.shape[1] - 1, 3), 0.1)

    gym = make_gym(character, once_ref)
    place_all(gym, 50)
    sim0 = [s.sim.pos.clone() for s in gym.shards]
    gym.step(policy)
    gym.close()
    assert len(seen) == THREADS  # one call per shard
    for kin_next in seen:
        assert torch.allclose(kin_next.pos, once_ref.state.pos[51].expand_as(kin_next.pos))
    slots = gym.shards[0].slots
    rec_sim, _, rec_target_rot, _ = slots.layout.split(slots.rows)
    expected = pd_targets(torch.full((18, 3), 0.1), once_ref.joint_rot[51], ALPHA)
    assert torch.allclose(rec_target_rot[0, 0], expected, atol=1e-6)
    assert torch.allclose(rec_sim[:, 0, :, :3], sim0[0])


def test_absolute_targets_are_the_policys_rotations(character: Character, once_ref: Reference):
    """gym.targets=absolute: the gym sends exp(alpha/2 o) itself (the mocap's rotation unused), and the zero
    policy's target is the rest pose; a gym.targets of no meaning is refused."""
    gym = make_gym(character, once_ref, targets="absolute")
    place_all(gym, 50)
    gym.step(lambda sim, kin_next: torch.full((sim.pos.shape[0], sim.pos.shape[1] - 1, 3), 0.1))
    gym.close()
    slots = gym.shards[0].slots
    rot = slots.layout.split(slots.rows)[2][0, 0]  # [J, 4], the first character's recorded targets
    assert torch.allclose(rot, pd_targets(torch.full((18, 3), 0.1), once_ref.joint_rot[51], ALPHA, absolute=True),
                          atol=1e-6)
    assert not torch.allclose(rot, pd_targets(torch.full((18, 3), 0.1), once_ref.joint_rot[51], ALPHA), atol=1e-3)
    with pytest.raises(SupertrackError, match=r"gym.targets='relative': one of \['offset', 'absolute'\]"):
        make_gym(character, once_ref, targets="relative")


def test_zero_policy_gives_zero_offsets():
    """zero_policy returns zeros of shape [N, B - 1, 3]."""
    sim = BodyState(torch.ones(4, 7, 3), torch.ones(4, 7, 3), torch.ones(4, 7, 4), torch.ones(4, 7, 3))
    out = zero_policy(sim, sim)
    assert out.shape == (4, 6, 3) and not out.any()


def test_target_velocity_off_gives_zero_target_velocities(character: Character, once_ref: Reference):
    """With target_velocity False the recorded target velocities are zero."""
    gym = make_gym(character, once_ref, target_velocity=False)
    place_all(gym, 110)
    eps = [ep for _, e in run(gym, 9) for ep in e]
    gym.close()
    assert eps and all(not ep.target_vel.any() for ep in eps)


def test_reset_lifts_lowest_geom_to_the_floor(character: Character, cyclic_ref: Reference):
    """After a reset no geom is below z = 0, and where the pose needed lifting the lowest one touches z = 0."""
    gym = make_gym(character, cyclic_ref)
    shard = gym.shards[0]
    model, data = shard.model, mujoco.MjData(shard.model)
    nq = shard.layout.nq
    checked = 0
    for frames in (None, [0, 7, 15, 22], [30, 37, 45, 52], None):  # None: a random reset
        if frames is None:
            shard.reset(torch.arange(4))
        else:
            shard.place(torch.arange(4), torch.zeros(4, dtype=torch.long), torch.tensor(frames))
        for i in range(len(shard.models)):
            data.qpos[:] = shard.state[i, 1 : 1 + nq]
            mujoco.mj_kinematics(model, data)
            low = lowest_point(model, data)
            row = int(shard.ref.frame_index(shard.clip[i : i + 1], shard.t[i : i + 1])[0])
            assert low >= -1e-5
            if float(shard.lift[row]) > 0:
                assert low < 1e-4
                checked += 1
    gym.close()
    assert checked > 0  # the synthetic walk's feet do reach below its root's 0.95 m


def test_nan_policy_ends_the_episode_after_one_step(character: Character, cyclic_ref: Reference):
    """A policy returning NaN ends every episode after one step (2 frames, not marked a fall); the last
    frame is non-finite as recorded, the characters are reset, and the next finite step is clean."""

    def nan_policy(sim: BodyState, kin_next: BodyState) -> torch.Tensor:
        return torch.full((sim.pos.shape[0], sim.pos.shape[1] - 1, 3), float("nan"))

    gym = make_gym(character, cyclic_ref)
    eps = gym.step(nan_policy)
    assert len(eps) == N
    for ep in eps:
        assert ep.length == 2 and not ep.fell
        assert torch.isfinite(ep.sim.flat()[0]).all()
        assert not torch.isfinite(ep.sim.pos[1]).all()
        assert torch.isnan(ep.target_rot).all()
    assert all(torch.isfinite(s.sim.flat()).all() for s in gym.shards)
    assert gym.step(zero_policy) == []
    assert all(torch.isfinite(s.sim.flat()).all() for s in gym.shards)
    gym.close()


def test_same_seed_gives_identical_episodes(character: Character, once_ref: Reference):
    """Two gyms with the same seed produce the same episodes, bit for bit; another seed starts elsewhere."""

    def episodes(seed: int) -> list[Episode]:
        gym = make_gym(character, once_ref, max_frames=12, seed=seed)
        out = [ep for _, eps in run(gym, 25) for ep in eps]
        gym.close()
        return out

    a, b, c = episodes(3), episodes(3), episodes(4)
    assert len(a) == len(b) >= N
    for x, y in zip(a, b, strict=True):
        assert x.clip == y.clip and x.length == y.length and x.fell == y.fell
        assert torch.equal(x.sim.flat(), y.sim.flat()) and torch.equal(x.kin.flat(), y.kin.flat())
        assert torch.equal(x.target_rot, y.target_rot) and torch.equal(x.target_vel, y.target_vel)
    assert not all(torch.equal(x.kin.pos[0], z.kin.pos[0]) for x, z in zip(a, c, strict=False))


def test_on_episode_gets_each_episode_as_it_ends(character: Character, once_ref: Reference):
    """With ``on_episode``, every finished episode goes to it (one call at a time) and step returns none;
    they are the same episodes, in each shard's order, as a gym with the same seed returns."""
    import threading

    returned = make_gym(character, once_ref, max_frames=12, seed=5)
    sunk = make_gym(character, once_ref, max_frames=12, seed=5)
    got: list[Episode] = []
    inside, overlaps = threading.Lock(), []

    def sink(ep: Episode) -> None:
        if not inside.acquire(blocking=False):
            overlaps.append(ep)
            return
        got.append(ep)
        inside.release()

    try:
        want = returned.step(steps=25)
        assert sunk.step(steps=25, on_episode=sink) == []
    finally:
        returned.close()
        sunk.close()
    assert not overlaps and len(got) == len(want) >= N
    key = lambda e: (e.clip, e.length, e.rows.sum().item())  # noqa: E731 (shards interleave their calls)
    assert sorted(map(key, got)) == sorted(map(key, want))


def test_a_failing_on_episode_leaves_no_shard_running(character: Character, once_ref: Reference):
    """When on_episode raises in one shard's thread, step raises only after every shard has finished its
    steps: nothing calls on_episode afterwards, and the episodes run without autograd."""
    import threading
    import time

    gym = make_gym(character, once_ref, max_frames=12, seed=5)
    first = gym.shards[0]
    calls: list[float] = []
    grad: list[bool] = []

    def sink(ep: Episode) -> None:
        calls.append(time.perf_counter())
        grad.append(torch.is_grad_enabled())
        if threading.current_thread().name.endswith("_0") and ep.clip == 0 and len(calls) > 2:
            raise RuntimeError("sink failed")

    try:
        with pytest.raises(RuntimeError, match="sink failed"):
            gym.step(steps=60, on_episode=sink)
        raised = time.perf_counter()
        time.sleep(0.2)
        assert all(t <= raised for t in calls), "a shard went on stepping after step raised"
        assert grad and not any(grad)
        assert first.clock.steps <= 60
    finally:
        gym.close()


def test_shard_clocks_count_only_gym_steps(character: Character, cyclic_ref: Reference):
    """A shard stepped directly (as evaluation does) leaves its clock alone; Gym.step fills it."""
    gym = make_gym(character, cyclic_ref)
    try:
        shard = gym.shards[0]
        shard.step()
        shard.advance()
        assert shard.clock.steps == 0 and shard.clock.physics == 0.0
        gym.step(steps=3)
        c = shard.clock
        assert c.steps == 3 and c.physics > 0 and c.python > 0 and c.waiting >= 0
    finally:
        gym.close()


def test_the_last_shard_steps_on_all_threads_with_the_same_results(character: Character, once_ref: Reference,
                                                                    monkeypatch: pytest.MonkeyPatch):
    """Once the other shard is done with its steps, the last one's physics runs on the gym's thread pool
    (here shard 0, whose own physics waits until shard 1 is done: a slow core, without a race on the
    machine's load); the episodes are bit for bit those of a gym that never does."""
    import time

    import supertrack.sim.shard as shard_module

    pooled: list[int] = []
    plain = shard_module.run_physics
    tails: list = []  # the gym's Tail, once built

    def run_physics(pool, models, *args):
        if pool is not None:
            pooled.append(len(models))
        elif len(models) == 5 and tails:  # shard 0 of 9 characters in 2 threads (5 and 4)
            deadline = time.monotonic() + 10.0
            while tails[0].running > 1 and time.monotonic() < deadline:
                time.sleep(0.001)
        plain(pool, models, *args)

    monkeypatch.setattr(shard_module, "run_physics", run_physics)

    def policy(sim: BodyState, kin_next: BodyState) -> torch.Tensor:
        return 0.2 * torch.sin(sim.pos[:, 1:, :1].expand(-1, -1, 3) * 5.0)

    episodes = []
    for tail in (True, False):
        gym = Gym(character, once_ref, GymConfig(characters=9, threads=2, max_frames=12, seed=3))
        tails[:] = [gym.tail] if tail else []
        if not tail:
            for shard in gym.shards:
                shard.tail = None
        try:
            episodes.append(gym.step(policy, steps=30))
        finally:
            gym.close()
        if tail:
            assert pooled and set(pooled) == {5}, "the slow shard's last steps did not use the pool"
    a, b = episodes
    assert len(a) == len(b) > 0
    for x, y in zip(a, b, strict=True):
        assert x.clip == y.clip and x.fell == y.fell and torch.equal(x.rows, y.rows)


def test_gym_rejects_mismatched_rates(character: Character, cyclic_ref: Reference):
    """Physics step times substeps must equal the reference frame time (2 x 1/240 s is not 1/60 s)."""
    with pytest.raises(ValueError, match="substeps"):
        Gym(character, cyclic_ref, GymConfig(characters=2, threads=1, substeps=2))


def test_compiled_steps_match_eager(character: Character, once_ref: Reference):
    """gym.compile only changes speed: the same seed gives the same episodes, states and resets."""
    def policy(sim: BodyState, kin_next: BodyState) -> torch.Tensor:
        return 0.3 * torch.sin(sim.pos[:, 1:, :1].expand(-1, -1, 3) * 7.0)  # some state feedback

    gyms = [Gym(character, once_ref, GymConfig(characters=12, threads=1, compile=c, seed=3)) for c in (False, True)]
    try:
        runs = [run(g, 90, policy) for g in gyms]
        assert len(runs[0]) >= 3  # several steps ended episodes (and reset characters)
        assert [k for k, _ in runs[0]] == [k for k, _ in runs[1]]  # the same steps end episodes
        for (_, a), (_, b) in zip(*runs, strict=True):
            assert [(e.length, e.clip, e.fell) for e in a] == [(e.length, e.clip, e.fell) for e in b]
            for x, y in zip(a, b, strict=True):
                assert torch.allclose(x.sim.pos, y.sim.pos, atol=1e-4)
                assert torch.allclose(x.target_rot, y.target_rot, atol=1e-5)
        eager, compiled = (g.shards[0] for g in gyms)
        assert torch.allclose(eager.sim.pos, compiled.sim.pos, atol=1e-4)
        assert torch.allclose(eager.kin_next.pos, compiled.kin_next.pos)
        # Placing a few characters, and more than one compiled block (START_POOL) at once.
        for n in (3, START_POOL + 5):
            clip, frame = torch.zeros(n, dtype=torch.long), torch.arange(n) % 100
            a, b = eager.maths.place(clip, frame), compiled.maths.place(clip, frame)
            for x, y in ((a.qpos, b.qpos), (a.qvel, b.qvel)):
                assert x.shape == y.shape == (n, x.shape[1]) and torch.allclose(x, y, atol=1e-6)
    finally:
        for g in gyms:
            g.close()


def test_shards_take_turns_outside_physics(character: Character, cyclic_ref: Reference):
    """Two shards' Python never runs at once (it would pass the GIL back and forth); physics overlaps.

    The policy sleeps, which releases the GIL: without the turns, the two shards' calls would overlap.
    """
    import threading
    import time

    spans: list[tuple[float, float, int]] = []
    lock = threading.Lock()

    def slow_policy(sim: BodyState, kin_next: BodyState) -> torch.Tensor:
        t0 = time.perf_counter()
        time.sleep(0.004)
        with lock:
            spans.append((t0, time.perf_counter(), threading.get_ident()))
        return zero_policy(sim, kin_next)

    gym = make_gym(character, cyclic_ref)
    try:
        gym.step(slow_policy, steps=6)
    finally:
        gym.close()
    spans.sort()
    assert len(spans) == 12 and len({t for _, _, t in spans}) == 2
    assert all(a[1] <= b[0] for a, b in zip(spans, spans[1:], strict=False))


def test_the_fall_rule_worked_by_hand():
    """has_fallen: head height off the reference's by more than 0.25 m, and only from frame 48; has_diverged:
    any non-finite coordinate."""
    from supertrack.sim.step import GymConfig, has_diverged, has_fallen

    pos = torch.zeros(4, 3, 3)
    pos[:, 1, 2] = torch.tensor([1.50, 1.20, 1.20, 1.74])  # body 1 is the head
    ref_head_z = torch.full((4,), 1.50)
    length = torch.tensor([100, 100, 47, 48])
    # off by 0, 0.30 (a fall), 0.30 before frame 48 (not yet), 0.24 (within)
    assert has_fallen(pos, ref_head_z, 1, length, GymConfig()).tolist() == [False, True, False, False]
    pos[2, 0, 0] = float("nan")
    assert has_diverged(pos).tolist() == [False, False, True, False]


def test_starts_are_drawn_by_the_clips_weights(character: Character):
    """Reference-state starts pick a clip with probability weight / sum of weights (a data spec's walk*10 against
    run: about 10 starts in 11 from walk), and a frame uniformly within it."""
    walk, run_ = synthetic_clip(frames=61), synthetic_clip(frames=61)
    ref = build_reference([walk, run_], character, weights=[10 * walk.duration, run_.duration])
    gym = make_gym(character, ref)
    try:
        clip, frame = gym.shards[0]._take_starts(START_POOL)[:2]
    finally:
        gym.close()
    share = (clip == 0).double().mean().item()
    sd = (10 / 11 * 1 / 11 / START_POOL) ** 0.5
    assert abs(share - 10 / 11) < 4 * sd
    assert 0 <= int(frame.min()) and int(frame.max()) < 60 and frame.double().std() > 10


def test_frames_before_a_fall_worked_by_hand():
    """A start `back` frames before a fall: a cyclic clip (60 frames) wraps, past its end too; a clip that plays
    once (61 frames, starts in [0, 60)) stops at its first frame and a frame short of its last."""
    from supertrack.sim.step import frames_before

    clip_len, cyclic = torch.tensor([60, 61]), torch.tensor([True, False])
    clip = torch.tensor([0, 0, 0, 1, 1, 1])
    frame = torch.tensor([40, 10, 125, 40, 10, 60])
    back = torch.tensor([30, 30, 5, 30, 30, 0])
    assert frames_before(clip, frame, back, clip_len, cyclic).tolist() == [10, 40, 0, 10, 0, 59]


def test_recent_falls_forget_the_oldest_first():
    """A memory of 4 falls given 5 holds the last 4, and draws only those, each with its own frame."""
    from supertrack.sim.shard import RecentFalls

    falls = RecentFalls(size=4)
    assert len(falls) == 0
    falls.add(torch.tensor([0, 1, 2]), torch.tensor([10, 11, 12]))
    falls.add(torch.tensor([3, 4]), torch.tensor([13, 14]))  # the first one is forgotten
    assert len(falls) == 4
    assert sorted(zip(falls.clip.tolist(), falls.frame.tolist(), strict=True)) == [(1, 11), (2, 12), (3, 13), (4, 14)]
    clip, frame = falls.draw(200, torch.Generator().manual_seed(0))
    assert set(clip.tolist()) == {1, 2, 3, 4} and torch.equal(frame, clip + 10)


def test_starts_before_falls_take_their_share_and_are_placed_where_they_say(character: Character,
                                                                            cyclic_ref: Reference):
    """gym.fall_starts=0.5, fall_starts_s=0.05 (3 frames) with one fall remembered at frame 30: about half the
    starts (and the uniform ones that land there by chance, 4 frames in 61) are in frames 27-30; each start's
    placement is the reference pose of its own (clip, frame)."""
    gym = make_gym(character, cyclic_ref, fall_starts=0.5, fall_starts_s=0.05)
    try:
        shard = gym.shards[0]
        shard.falls.add(torch.tensor([0]), torch.tensor([30]))
        clip, frame, placed, from_fall = shard._take_starts(1000)
        again = shard.maths.place(clip, frame)
    finally:
        gym.close()
    near = ((frame >= 27) & (frame <= 30)).double().mean().item()
    expected = 0.5 + 0.5 * 4 / 61
    assert abs(near - expected) < 4 * (expected * (1 - expected) / 1000) ** 0.5
    assert int(frame.max()) > 40  # the other half uniform
    assert torch.equal(placed.qpos, again.qpos) and torch.equal(placed.kin.pos, again.kin.pos)
    assert bool(((frame >= 27) & (frame <= 30))[from_fall].all())  # each start said to be before the fall is
    assert abs(from_fall.double().mean().item() - 0.5) < 4 * (0.25 / 1000) ** 0.5


def test_the_falls_remembered_are_every_episodes_or_only_those_of_uniform_starts(character: Character,
                                                                                 cyclic_ref: Reference):
    """Every character starts at frame 0 (a uniform start's kind: placed, not before a fall) and falls at each
    5th frame (a fall rule every state breaks, from frame 5), with fall_starts=1. The first falls (step 5) are
    remembered, 8; the restarts are all before those falls, and their own falls (step 10) are remembered too by
    default (gym.fall_memory=all: 16), not with fall_memory=uniform (still 8), where a spot no start survives
    cannot fill the memory from the starts before it. Another memory rule is refused, naming the setting."""
    from supertrack.sim.step import check_gym

    def remembered(**cfg) -> list[int]:
        gym = make_gym(character, cyclic_ref, min_frames=5, fall_height=-1.0, fall_starts=1.0, fall_starts_s=0.05,
                       **cfg)
        try:
            place_all(gym, 0)
            counts = []
            for _ in range(2):
                ends = run(gym, 5)
                assert [k for k, _ in ends] == [5] and len(ends[0][1]) == N and all(ep.fell for ep in ends[0][1])
                counts.append(sum(len(s.falls) for s in gym.shards))
                assert all(bool(s.from_fall.all()) for s in gym.shards)  # every restart is before a fall
            return counts
        finally:
            gym.close()

    assert remembered() == [N, 2 * N]
    assert remembered(fall_memory="uniform") == [N, N]
    with pytest.raises(SupertrackError, match=r"gym.fall_memory='some': one of \['all', 'uniform'\]"):
        check_gym(GymConfig(fall_memory="some"))


def test_a_gym_with_fall_starts_restarts_its_fallen_characters_just_before_their_falls(character: Character,
                                                                                       cyclic_ref: Reference):
    """Every character starts at frame 0 and falls at frame 5 (a fall rule every state breaks, from frame 5);
    with fall_starts=1 and 3 frames back every restart is in frames 2-5. Without it (the default) the gym
    remembers no falls and its restarts are uniform over the clip."""
    def restarts(**cfg) -> tuple[torch.Tensor, int]:
        gym = make_gym(character, cyclic_ref, min_frames=5, fall_height=-1.0, **cfg)
        try:
            place_all(gym, 0)
            ends = run(gym, 5)
            assert [k for k, _ in ends] == [5] and all(ep.fell for ep in ends[0][1])  # all fell, at step 5
            return torch.cat([s.t for s in gym.shards]), sum(len(s.falls) for s in gym.shards)
        finally:
            gym.close()

    t, remembered = restarts(fall_starts=1.0, fall_starts_s=0.05)
    assert remembered == N and 2 <= int(t.min()) and int(t.max()) <= 5
    t, remembered = restarts()
    assert remembered == 0 and int(t.max()) > 5


def test_watching_and_evaluating_start_uniformly():
    """Evaluation and the viewer take the run's gym with episodes uncapped, the maths eager and no starts
    before falls; the rest as the run had it. A share of starts outside 0-1 is refused."""
    from supertrack.sim.step import check_gym, for_watching

    cfg = for_watching(GymConfig(characters=64, fall_starts=0.5, max_frames=512, compile=True, fall_height=0.3))
    assert (cfg.fall_starts, cfg.max_frames, cfg.compile, cfg.characters, cfg.fall_height) == (0.0, 0, False, 64, 0.3)
    with pytest.raises(SupertrackError, match=r"gym.fall_starts=1.5: a share of the starts, from 0 to 1"):
        check_gym(GymConfig(fall_starts=1.5))
