"""Writing BVH: a clip written and read back is the same motion (joint positions to a tenth of a millimetre)."""

from __future__ import annotations

from pathlib import Path

import torch
from conftest import synthetic_clip

from supertrack.mocap.bvh import write_bvh
from supertrack.mocap.database import load_database
from supertrack.mocap.skeleton import forward_kinematics


def test_a_written_clip_reads_back_as_the_same_motion(tmp_path: Path):
    clip = synthetic_clip(90)
    path = write_bvh(clip, tmp_path / "walk.bvh")
    back = load_database(str(path), progress=lambda m: None).clips[0]
    assert sorted(back.skeleton.names) == sorted(clip.skeleton.names) and back.num_frames == 90
    assert (back.units, back.up, back.fps) == ("cm", "z", 60.0)
    order = [back.skeleton.names.index(n) for n in clip.skeleton.names]  # the file lists joints depth first
    a, _ = forward_kinematics(clip.skeleton, clip.root_pos, clip.rot_l)
    b, _ = forward_kinematics(back.skeleton, back.root_pos, back.rot_l)
    assert torch.allclose(a, b[:, order], atol=1e-4)
