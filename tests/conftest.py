"""Shared fixtures: a small synthetic humanoid skeleton and clip, built in code (no data files)."""

from __future__ import annotations

import contextlib
import dataclasses
import math
import shutil
import socket
from pathlib import Path

import pytest
import torch

from supertrack.math.quat import quat_from_euler
from supertrack.mocap.skeleton import Clip, Skeleton
from supertrack.mocap.synthetic import write_synthetic_deepmimic  # noqa: F401  (tests import it from here)

SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"

_JOINTS = [  # name, parent, offset (m, Z up, facing -Y)
    ("pelvis", None, (0, 0, 0)),
    ("spine", "pelvis", (0, 0, 0.1)),
    ("chest", "spine", (0, 0, 0.2)),
    ("neck", "chest", (0, 0, 0.25)),
    ("head", "neck", (0, 0, 0.1)),
    ("l_hip", "pelvis", (0.1, 0, -0.05)),
    ("l_knee", "l_hip", (0, 0, -0.42)),
    ("l_ankle", "l_knee", (0, 0, -0.42)),
    ("l_toe", "l_ankle", (0, -0.12, -0.06)),
    ("r_hip", "pelvis", (-0.1, 0, -0.05)),
    ("r_knee", "r_hip", (0, 0, -0.42)),
    ("r_ankle", "r_knee", (0, 0, -0.42)),
    ("r_toe", "r_ankle", (0, -0.12, -0.06)),
    ("l_shoulder", "chest", (0.18, 0, 0.2)),
    ("l_elbow", "l_shoulder", (0.28, 0, 0)),
    ("l_wrist", "l_elbow", (0.25, 0, 0)),
    ("r_shoulder", "chest", (-0.18, 0, 0.2)),
    ("r_elbow", "r_shoulder", (-0.28, 0, 0)),
    ("r_wrist", "r_elbow", (-0.25, 0, 0)),
]
_END_SITES = {"head": (0, 0, 0.15), "l_toe": (0, -0.06, 0), "r_toe": (0, -0.06, 0),
              "l_wrist": (0.08, 0, 0), "r_wrist": (-0.08, 0, 0)}


def chain_bvh_text(rows: list[list], frame_time: str, spine: float = 50.0, declared: int | None = None) -> str:
    """A Y-up BVH of a 3-joint chain, Hips -> Spine -> Head (+ End Site), 170 units tall with the
    default ``spine``: one frame line per entry of ``rows`` (9 values: root position and Z, Y, X
    rotations, then the spine's Z, X, Y rotations). ``frame_time`` is written as given, ``declared``
    (default ``len(rows)``) as the header's frame count."""
    lines = [
        "HIERARCHY", "ROOT Hips", "{", "  OFFSET 0 90 0",
        "  CHANNELS 6 Xposition Yposition Zposition Zrotation Yrotation Xrotation",
        "  JOINT Spine", "  {", f"    OFFSET 0 {spine:g} 0", "    CHANNELS 3 Zrotation Xrotation Yrotation",
        "    JOINT Head", "    {", "      OFFSET 0 60 0", "      End Site", "      {", "        OFFSET 0 60 0",
        "      }", "    }", "  }", "}",
        "MOTION", f"Frames: {len(rows) if declared is None else declared}", f"Frame Time: {frame_time}",
    ]
    return "\n".join(lines + [" ".join(str(v) for v in r) for r in rows]) + "\n"


def synthetic_skeleton() -> Skeleton:
    names = [j[0] for j in _JOINTS]
    parents = [-1 if p is None else names.index(p) for _, p, _ in _JOINTS]
    offsets = torch.tensor([o for _, _, o in _JOINTS], dtype=torch.float64)
    dofs = ["free"] + ["ball"] * (len(names) - 1)
    axes = torch.zeros(len(names), 3, dtype=torch.float64)
    axes[:, 0] = 1.0
    ends = {names.index(k): torch.tensor(v, dtype=torch.float64) for k, v in _END_SITES.items()}
    return Skeleton(names, parents, offsets, dofs, axes, ends)


def synthetic_clip(frames: int = 120, fps: float = 60.0, cyclic: bool = False) -> Clip:
    """A gentle walk-like motion: legs swing about X, arms sway, the root moves along -Y."""
    skel = synthetic_skeleton()
    t = torch.arange(frames, dtype=torch.float64) / fps
    phase = 2 * math.pi * t  # one cycle a second
    euler = torch.zeros(frames, skel.num_joints, 3, dtype=torch.float64)
    for side, sign in (("l", 1.0), ("r", -1.0)):
        euler[:, skel.index(f"{side}_hip"), 0] = 0.4 * sign * torch.sin(phase)
        euler[:, skel.index(f"{side}_knee"), 0] = 0.3 * (1 - torch.cos(phase + sign * 1.0))
        euler[:, skel.index(f"{side}_shoulder"), 1] = sign * (1.2 + 0.1 * torch.sin(phase))
    rot_l = quat_from_euler(euler, "xyz")
    root = torch.stack((0 * t, -1.0 * t, 0.95 + 0.02 * torch.sin(2 * phase)), dim=-1)
    return Clip("synthetic", skel, root, rot_l, fps, cyclic=cyclic, source="<synthetic>",
                source_fps=fps)


def synthetic_match_config():
    """The motion-matching joints (hips, feet) of the synthetic skeleton."""
    from supertrack.control.features import MatchConfig

    return MatchConfig(hips="pelvis", left_hip="l_hip", right_hip="r_hip", left_foot="l_ankle", right_foot="r_ankle")


def synthetic_walks() -> list[Clip]:
    """Two straight walks along -Y (the synthetic clip, 4 s), one of them faster by a quarter: a locomotion
    database for the motion-matching tests."""
    slow = synthetic_clip(240)
    fast = dataclasses.replace(slow, name="fast", root_pos=slow.root_pos * torch.tensor([1.0, 1.25, 1.0],
                                                                                        dtype=torch.float64))
    return [slow, fast]


def synthetic_deepmimic(folder: Path):
    """The DeepMimic humanoid (hinge knees and elbows) and its reference of the synthetic DeepMimic
    motion written into ``folder``: what :func:`deepmimic_walk` gives, without the shared data."""
    from supertrack.character.reference import build_reference
    from supertrack.character.registry import get_character
    from supertrack.mocap.database import load_database

    db = load_database(str(write_synthetic_deepmimic(folder)), progress=lambda _: None)
    char = get_character("auto", db)
    return char, build_reference(db.clips, char, db.weights)


@pytest.fixture(scope="session")
def hinged_humanoid(tmp_path_factory: pytest.TempPathFactory):
    """``(character, reference)`` of :func:`synthetic_deepmimic`, built once."""
    return synthetic_deepmimic(tmp_path_factory.mktemp("synthetic_deepmimic"))


def deepmimic_walk(monkeypatch: pytest.MonkeyPatch):
    """The DeepMimic humanoid (hinge knees and elbows) and its walk reference from the shared data
    (never downloaded); the test is skipped where the shared data is not."""
    from supertrack.character.reference import build_reference
    from supertrack.character.registry import get_character
    from supertrack.mocap.database import load_database

    if not SHARED_DATA.exists():
        pytest.skip("needs the shared motion data")
    monkeypatch.setenv("SUPERTRACK_DATA_DIR", str(SHARED_DATA / "deepmimic"))
    db = load_database("deepmimic:walk", progress=lambda _: None)
    char = get_character("auto", db)
    return char, build_reference(db.clips, char, db.weights)


@pytest.fixture(autouse=True)
def keep_torch_threads():
    """Put torch's thread count back after each test (trainers and CLI commands set it)."""
    threads = torch.get_num_threads()
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="session")
def character():
    """The character built from the synthetic skeleton."""
    from supertrack.character.from_skeleton import build_from_skeleton

    clip = synthetic_clip()
    return build_from_skeleton(clip.skeleton, "syn", [clip])


@pytest.fixture(scope="session")
def reference(character):
    """The 120-frame synthetic walk on the synthetic character."""
    from supertrack.character.reference import build_reference

    return build_reference([synthetic_clip()], character)


@pytest.fixture
def skeleton() -> Skeleton:
    return synthetic_skeleton()


@pytest.fixture
def clip() -> Clip:
    return synthetic_clip()


# `--set`s that make `supertrack train` a tiny run of seconds (for tests that train through the CLI).
TINY_TRAIN = ["compile=false", "gym.compile=false", "gym.characters=8", "world_model.net.units=32",
              "policy.net.units=32", "world_model.batch=16", "policy.batch=8", "policy.window=8",
              "min_buffer_frames=200"]

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")  # for the viewer's page tests


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def untrained_run(clip, tmp_path: Path):
    """An untrained run of the synthetic character (its policy starts near plain PD) on two copies of the clip."""
    from supertrack.character.from_skeleton import build_from_skeleton
    from supertrack.character.reference import build_reference
    from supertrack.eval.run import Run
    from supertrack.learn.config import preset
    from supertrack.learn.features import fit_stats
    from supertrack.learn.networks import NetConfig
    from supertrack.learn.trainer import build_models

    character = build_from_skeleton(clip.skeleton, "synthetic", [clip])
    ref = build_reference([clip, dataclasses.replace(clip, name="second")], character)
    cfg = preset("cpu")
    cfg.policy.net = cfg.world_model.net = NetConfig(2, 32)
    cfg.gym.compile = False
    torch.manual_seed(0)
    return Run(tmp_path, cfg, character, ref, build_models(cfg, character, fit_stats(ref, character)), 0, 0)


@contextlib.contextmanager
def viewer_page(viewer):
    """``viewer`` started and its page open in headless Chromium (playwright), the canvas there; both
    stopped after. Skips without playwright."""
    try:
        playwright = pytest.importorskip("playwright.sync_api", reason="needs playwright (the dev extra)")
        viewer.start()
        with playwright.sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, headless=True,
                                        args=["--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader"])
            page = browser.new_page(viewport={"width": 640, "height": 480})
            page.goto(f"http://127.0.0.1:{viewer.port}")
            page.wait_for_selector("canvas", timeout=60_000)
            yield page
            browser.close()
    finally:
        viewer.stop()

