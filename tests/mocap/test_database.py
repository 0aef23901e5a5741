"""Tests of loading motion files into a 60 Hz Z-up database (tiny BVH files, and the real data)."""

from __future__ import annotations

import dataclasses
import math
import shutil
from pathlib import Path

import pytest
import torch
from conftest import SHARED_DATA, chain_bvh_text, write_synthetic_deepmimic

from supertrack.errors import SupertrackError
from supertrack.math.quat import quat_angle, quat_from_axis_angle
from supertrack.mocap.bvh import read_bvh
from supertrack.mocap.database import Database, clip_summary, load_database, upright_stretches
from supertrack.mocap.skeleton import forward_kinematics

D = torch.float64
LAFAN_WALK = SHARED_DATA / "lafan1" / "walk4_subject1.bvh"
CMU_131 = SHARED_DATA / "cmu" / "131_01.bvh"
needs_data = pytest.mark.skipif(not SHARED_DATA.exists(), reason="needs the shared motion data")


def quiet(_: str) -> None:
    """A progress callback that prints nothing."""


def tiny_bvh(path: Path, spine_cm: float = 50.0, frames: int = 5) -> Path:
    """A Y-up BVH in cm at 30 Hz: Hips -> Spine -> Head (170 cm tall); the root walks 3 cm a frame
    along +Z and the spine turns 10 degrees a frame about Y."""
    rows = [[0, 90, 3 * k, 0, 0, 0, 0, 0, 10 * k] for k in range(frames)]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(chain_bvh_text(rows, f"{1 / 30:.15f}", spine_cm))
    return path


def standing_extent(db: Database) -> torch.Tensor:
    """``[3]`` extent along x, y, z of the joints in the first frame of the first clip (m)."""
    c = db.clips[0]
    pos, _ = forward_kinematics(c.skeleton, c.root_pos[:1], c.rot_l[:1])
    return pos[0].max(0).values - pos[0].min(0).values


@pytest.fixture
def deepmimic_env(monkeypatch: pytest.MonkeyPatch) -> None:
    """Point the DeepMimic loader at the shared data (never the network)."""
    monkeypatch.setenv("SUPERTRACK_DATA_DIR", str(SHARED_DATA / "deepmimic"))


def test_tiny_bvh_becomes_60hz_z_up_metres(tmp_path: Path):
    """A 5-frame 30 Hz Y-up cm BVH loads as 9 frames at 60 Hz, Z-up, in metres, worked out by hand."""
    db = load_database(str(tiny_bvh(tmp_path / "a.bvh")), progress=quiet)
    assert db.kind == "bvh" and db.character_file is None and len(db.clips) == 1
    c = db.clips[0]
    assert c.fps == 60.0 and c.num_frames == 9 and c.units == "cm" and not c.cyclic
    assert math.isclose(c.source_fps, 30.0, rel_tol=1e-6)
    assert torch.allclose(c.skeleton.offsets, torch.tensor([[0, 0, 0], [0, 0, 0.5], [0, 0, 0.6]], dtype=D))
    # (x, y, z) Y-up -> (x, -z, y): the root at (0, 90, 3k) cm is at (0, -0.03k, 0.9) m; 60 Hz halves k.
    expected_root = torch.stack((torch.zeros(9, dtype=D), -0.015 * torch.arange(9, dtype=D),
                                 torch.full((9,), 0.9, dtype=D)), -1)
    assert torch.allclose(c.root_pos, expected_root, atol=1e-9)
    # 10 degrees a 30 Hz frame about Y-up's up axis is 5 degrees a 60 Hz frame about Z.
    expected = quat_from_axis_angle(torch.tensor([0.0, 0.0, 1.0], dtype=D).expand(9, 3),
                                    torch.deg2rad(5.0 * torch.arange(9, dtype=D)))
    assert float(quat_angle(c.rot_l[:, 1], expected).max()) < 1e-9
    summary = clip_summary(c)
    assert summary["frames_60hz"] == 9 and summary["joints"] == 3 and math.isclose(summary["height_m"], 1.1)


def test_one_skeleton_in_two_files_makes_one_database(tmp_path: Path):
    """Two files on the same skeleton load together, tagged by kind, name and folder, weighted by duration."""
    tiny_bvh(tmp_path / "walks" / "a.bvh", frames=5)
    tiny_bvh(tmp_path / "walks" / "b.bvh", frames=9)
    db = load_database(str(tmp_path / "walks"), progress=quiet)
    assert [c.name for c in db.clips] == ["a", "b"]
    assert db.tags[0] == {"bvh", "a", "walks"}
    assert db.weights == pytest.approx([4 / 30, 8 / 30])
    assert db.num_frames == 9 + 17
    assert [c.name for c in db.select("b").clips] == ["b"]
    with pytest.raises(SupertrackError, match="known tags"):
        db.select("run")


def zup_tiny_bvh(path: Path, frames: int = 5) -> Path:
    """:func:`tiny_bvh` written Z-up: every offset and position turned +90 degrees about X ((x, y, z) ->
    (x, -z, y)), so a rotation about the file's Y becomes one about Z and one about Z one about -Y."""
    lines = [
        "HIERARCHY", "ROOT Hips", "{", "  OFFSET 0 0 90",
        "  CHANNELS 6 Xposition Yposition Zposition Yrotation Zrotation Xrotation",
        "  JOINT Spine", "  {", "    OFFSET 0 0 50", "    CHANNELS 3 Yrotation Xrotation Zrotation",
        "    JOINT Head", "    {", "      OFFSET 0 0 60", "      End Site", "      {", "        OFFSET 0 0 60",
        "      }", "    }", "  }", "}",
        "MOTION", f"Frames: {frames}", f"Frame Time: {1 / 30:.15f}",
    ]
    lines += [f"0 {-3 * k} 90 0 0 0 0 0 {10 * k}" for k in range(frames)]
    path.write_text("\n".join(lines) + "\n")
    return path


def test_a_z_up_file_loads_as_its_y_up_twin(tmp_path: Path):
    """The up axis is found from the standing height: the Z-up copy of a Y-up file gives the same clip
    (offsets, root path, rotations), and says it was Z-up."""
    y = load_database(str(tiny_bvh(tmp_path / "y.bvh")), progress=quiet).clips[0]
    z = load_database(str(zup_tiny_bvh(tmp_path / "z.bvh")), progress=quiet).clips[0]
    assert (y.up, z.up, z.units) == ("y", "z", "cm")
    assert torch.allclose(z.skeleton.offsets, y.skeleton.offsets, atol=1e-12)
    assert torch.allclose(z.root_pos, y.root_pos, atol=1e-12)
    assert float(quat_angle(z.rot_l, y.rot_l).max()) < 1e-9
    assert clip_summary(z)["up"] == "z"


def test_a_skeleton_of_no_human_height_names_both_axes(tmp_path: Path):
    """A skeleton 5 units tall along Y and flat along Z fits no unit on either axis: the error says so."""
    path = tiny_bvh(tmp_path / "toy.bvh")
    path.write_text(path.read_text().replace("OFFSET 0 90 0", "OFFSET 0 1 0").replace("OFFSET 0 50 0", "OFFSET 0 2 0")
                    .replace("OFFSET 0 60 0", "OFFSET 0 1 0"))
    with pytest.raises(SupertrackError, match=r"up axis and length units.*rest pose X 0, Y 4, Z 0; frame 1 X 0"):
        load_database(str(path), progress=quiet)


def test_a_z_up_file_with_depth_is_not_taken_for_a_small_y_up_one(tmp_path: Path):
    """A Z-up file 170 cm tall with 30 cm of depth along Y: the depth would pass for a CMU-units height, but Z
    is the longer axis, so it is Z-up in cm."""
    path = zup_tiny_bvh(tmp_path / "z.bvh")
    path.write_text(path.read_text().replace("    OFFSET 0 0 50", "    OFFSET 0 -30 50"))
    m = read_bvh(path)
    assert (m.units, m.up) == ("cm", "z")


def test_exclude_leaves_out_tagged_clips(tmp_path: Path):
    """``#exclude=`` drops the clips carrying a tag: a name word without its digits, or a folder;
    excluding everything is an error that lists the tags there are."""
    tiny_bvh(tmp_path / "takes" / "walk1_subject1.bvh")
    tiny_bvh(tmp_path / "takes" / "ground2_subject2.bvh")
    db = load_database(f"{tmp_path / 'takes'}#exclude=ground", progress=quiet)
    assert [c.name for c in db.clips] == ["walk1_subject1"]
    assert {"walk1", "walk", "subject1", "subject", "takes", "bvh"} <= db.tags[0]
    db = load_database(f"{tmp_path / 'takes'}#exclude=Subject2,nothing", progress=quiet)  # any case
    assert [c.name for c in db.clips] == ["walk1_subject1"]
    with pytest.raises(SupertrackError, match=r"leaves no clip.*'ground'"):
        load_database(f"{tmp_path / 'takes'}#exclude=takes", progress=quiet)
    # #tag= adds tags of the user's own to that spec's clips, which #exclude= then finds as well.
    db = load_database([f"{tmp_path / 'takes' / 'walk1_subject1.bvh'}#tag=Loco",
                        str(tmp_path / "takes" / "ground2_subject2.bvh")], progress=quiet)
    assert "loco" in db.tags[0] and "loco" not in db.tags[1]
    with pytest.raises(SupertrackError, match="leaves no clip"):
        load_database(f"{tmp_path / 'takes'}#tag=mine#exclude=mine", progress=quiet)


def test_seconds_keep_a_span_of_each_clip(tmp_path: Path):
    """``#seconds=A-B`` keeps frames A*60 .. B*60 of the 60 Hz clip, as a one-shot clip named
    ``name[A-Bs]``; the same file whole and cut gives two clips; a span past the end is an error."""
    path = tiny_bvh(tmp_path / "a.bvh", frames=31)  # 1 s at 30 Hz: 61 frames at 60 Hz
    whole = load_database(str(path), progress=quiet).clips[0]
    db = load_database([str(path), f"{path}#seconds=0.25-0.5"], progress=quiet)
    assert [c.name for c in db.clips] == ["a", "a[0.25-0.5s]"]
    cut = db.clips[1]
    assert cut.num_frames == 16 and not cut.cyclic
    assert torch.equal(cut.root_pos, whole.root_pos[15:31]) and torch.equal(cut.rot_l, whole.rot_l[15:31])
    assert db.weights[1] == pytest.approx(0.25)
    assert load_database(f"{path}#seconds=0.5-", progress=quiet).clips[0].num_frames == 31
    past_end = load_database(f"{path}#seconds=0.5-9", progress=quiet).clips[0]
    assert past_end.name == "a[0.5-1s]" and past_end.num_frames == 31  # named after the span kept
    with pytest.raises(SupertrackError, match="fewer than two frames"):
        load_database(f"{path}#seconds=2-3", progress=quiet)


def with_root_heights(clip, heights: list[tuple[int, float]]):
    """``clip`` with its root at each ``(frames, height)`` in turn, as many frames of each as said."""
    z = torch.cat([torch.full((n,), h, dtype=clip.root_pos.dtype) for n, h in heights])
    root = clip.root_pos[:1].repeat(z.numel(), 1)
    root[:, 2] = z
    return dataclasses.replace(clip, root_pos=root, rot_l=clip.rot_l[:1].repeat(z.numel(), 1, 1))


def test_upright_stretches_leave_out_the_low_parts_and_the_way_down(tmp_path: Path):
    """A worked case at 60 Hz: 10 s at 0.9 m but for 1 s at 0.1 m (frames 240-299). With a 0.5-m bar
    and 0.5 s of margin, frames 210-329 go; frames 0-209 (3.5 s) and 330-599 (4.5 s) stay, each a
    one-shot clip named after its span, the first only when stretches of 3.5 s are long enough."""
    base = load_database(str(tiny_bvh(tmp_path / "x.bvh")), progress=quiet).clips[0]
    clip = with_root_heights(base, [(240, 0.9), (60, 0.1), (300, 0.9)])
    got = upright_stretches(clip, 0.5, margin_s=0.5, min_s=3.5)
    assert [c.name for c in got] == ["x[0-3.48s]", "x[5.5-9.98s]"]
    assert [c.num_frames for c in got] == [210, 270] and not any(c.cyclic for c in got)
    assert torch.equal(got[1].root_pos, clip.root_pos[330:600]) and torch.equal(got[1].rot_l, clip.rot_l[330:600])
    assert [c.name for c in upright_stretches(clip, 0.5, margin_s=0.5, min_s=4.0)] == ["x[5.5-9.98s]"]
    assert upright_stretches(clip, 0.05) == [clip]  # never below the bar: the clip itself, whole
    assert upright_stretches(clip, 0.95) == []  # always below it: nothing
    # The first frame low: the margin reaches past the clip's start, and what follows starts after it.
    early = with_root_heights(base, [(10, 0.1), (290, 0.9)])
    assert [c.name for c in upright_stretches(early, 0.5)] == ["x[0.67-4.98s]"]


def test_root_above_in_a_spec_splits_the_takes_it_names(tmp_path: Path):
    """``#root-above=H`` splits each clip into its stretches above ``H``, each tagged as its take (so
    ``#exclude=`` and the per-take figures still find it) and weighed by its own duration; a take that
    never goes low stays whole; nothing left is an error that says why."""
    rows = [[0, 90 if not 60 <= k < 90 else 10, 0, 0, 0, 0, 0, 0, 0] for k in range(300)]  # 10 s at 30 Hz
    (tmp_path / "takes").mkdir()
    (tmp_path / "takes" / "lie1_subject1.bvh").write_text(chain_bvh_text(rows, f"{1 / 30:.15f}"))
    tiny_bvh(tmp_path / "takes" / "walk1_subject1.bvh", frames=300)
    lines = []
    db = load_database(f"{tmp_path / 'takes'}#root-above=0.5", progress=lines.append)
    # At 60 Hz the root is low in frames 120-178; with the margin, frames 90-208 go. Frames 0-89 (1.5 s)
    # are under the 2 s a stretch needs; frames 209-598 stay.
    assert [c.name for c in db.clips] == ["lie1_subject1[3.48-9.97s]", "walk1_subject1"]
    assert db.clips[0].num_frames == 390
    assert "lie1" in db.tags[0] and "lie1_subject1" in db.tags[0]
    assert db.weights[0] == pytest.approx(db.clips[0].duration)
    assert any("lie1_subject1: 1 stretch with the root above 0.5 m kept" in line for line in lines)
    with pytest.raises(SupertrackError, match="#root-above= leaves no stretch"):
        load_database(f"{tmp_path / 'takes' / 'lie1_subject1.bvh'}#root-above=1.5", progress=quiet)


def test_weights_scale_each_specs_starts(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    """A clip's sampling weight is its duration times its spec's weight: ``#weight=`` on a file, ``NAME*W`` in a
    deepmimic: list (here two synthetic DeepMimic clips of one length, so walk's weight is 10 times run's); a clip
    named twice keeps the weight of its first naming."""
    a, b = tiny_bvh(tmp_path / "a.bvh", frames=31), tiny_bvh(tmp_path / "b.bvh", frames=16)
    db = load_database([f"{a}#weight=3", str(b)], progress=quiet)
    assert db.weights == pytest.approx([3 * 1.0, 0.5])
    motion = write_synthetic_deepmimic(tmp_path / "dm")
    for name in ("walk", "run"):
        shutil.copy(motion, tmp_path / "dm" / f"humanoid3d_{name}.txt")
    monkeypatch.setenv("SUPERTRACK_DATA_DIR", str(tmp_path / "dm"))
    db = load_database("deepmimic:walk*10,run", progress=quiet)
    assert [c.name for c in db.clips] == ["walk", "run"]
    assert db.weights[0] == pytest.approx(10 * db.weights[1]) and db.weights[1] == pytest.approx(db.clips[1].duration)
    again = load_database(["deepmimic:walk*10", "deepmimic:walk,run"], progress=quiet)
    assert [c.name for c in again.clips] == ["walk", "run"] and again.weights == pytest.approx(db.weights)


def test_two_skeletons_in_one_database_raise(tmp_path: Path):
    """Files whose skeletons differ (here one bone 10 cm shorter) cannot share a database."""
    a = tiny_bvh(tmp_path / "a.bvh")
    b = tiny_bvh(tmp_path / "b.bvh", spine_cm=40.0)
    with pytest.raises(SupertrackError, match=r"2 different skeletons.*skeleton 1 \(3 joints\): a\.bvh; "
                                              r"skeleton 2 \(3 joints\): b\.bvh"):
        load_database([str(a), str(b)], progress=quiet)


@needs_data
def test_deepmimic_walk_is_60hz_cyclic_z_up(deepmimic_env: None):
    """deepmimic:walk is one cyclic 60 Hz clip on the 15-joint humanoid, standing 1.2-1.8 m along z."""
    db = load_database("deepmimic:walk", progress=quiet)
    assert db.kind == "deepmimic" and db.character_file is not None and db.character_file.exists()
    c = db.clips[0]
    assert len(db.clips) == 1 and c.fps == 60.0 and c.cyclic and c.skeleton.num_joints == 15
    ext = standing_extent(db)
    assert 1.2 <= float(ext[2]) <= 1.8 and float(ext[2]) > float(ext[:2].max())
    pos, _ = forward_kinematics(c.skeleton, c.root_pos[:1], c.rot_l[:1])
    assert float(pos[0, c.skeleton.index("neck"), 2]) > float(pos[0, 0, 2]) > float(pos[0, :, 2].min())
    # make_seamless closed the loop: the last frame's rotations are the first's.
    assert float(quat_angle(c.rot_l[-1], c.rot_l[0]).max()) < 1e-5


@needs_data
@pytest.mark.parametrize("path", [LAFAN_WALK, CMU_131], ids=["lafan1", "cmu"])
def test_bvh_files_are_60hz_z_up(path: Path):
    """LaFAN1 walk4 and CMU 131_01 load at 60 Hz, Z-up, 1.2-2.0 m tall along z, feet near the floor."""
    db = load_database(str(path), progress=quiet)
    c = db.clips[0]
    assert c.fps == 60.0 and not c.cyclic
    assert math.isclose(c.duration * 60.0, c.num_frames - 1)
    ext = standing_extent(db)
    assert 1.2 <= float(ext[2]) <= 2.0 and float(ext[2]) > float(ext[:2].max())
    pos, _ = forward_kinematics(c.skeleton, c.root_pos[:1], c.rot_l[:1])
    assert -0.05 < float(pos[0, :, 2].min()) < 0.15  # the lowest joint (a toe or ankle) near z = 0


@needs_data
def test_mixing_lafan1_and_cmu_raises():
    """LaFAN1 and CMU skeletons differ, so one database cannot hold both."""
    with pytest.raises(SupertrackError, match="different skeletons.*walk4_subject1.bvh.*131_01.bvh"):
        load_database([str(LAFAN_WALK), str(CMU_131)], progress=quiet)
