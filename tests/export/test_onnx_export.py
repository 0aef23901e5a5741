"""Tests of the ONNX export: ONNX Runtime agrees with PyTorch, the sidecar describes the file, int8 runs,
the runtime and the example need no torch, and the example's MuJoCo helpers match the gym's."""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import mujoco
import numpy as np
import pytest
import torch
from conftest import SHARED_DATA, deepmimic_walk

from supertrack.character.character import Character
from supertrack.character.kinematics import Kinematics
from supertrack.character.reference import Reference
from supertrack.eval.run import Run
from supertrack.export.eval_onnx import OnnxOffsets
from supertrack.export.graph import ExportedPolicy, example_inputs, reference_targets
from supertrack.export.onnx_export import export_run, write_policy
from supertrack.export.runtime import INPUTS, OnnxPolicy
from supertrack.learn.config import preset
from supertrack.learn.features import Normalizer, fit_stats
from supertrack.learn.networks import NetConfig, Policy
from supertrack.learn.trainer import build_models
from supertrack.math.quat import quat_from_axis_angle, quat_normalize
from supertrack.math.targets import ALPHA, mask_hinges, pd_targets
from supertrack.sim.shard import GymShard
from supertrack.sim.step import GymConfig
from supertrack.state import BodyState

ROOT = Path(__file__).resolve().parents[2]
EXAMPLE = ROOT / "examples" / "track_with_onnx.py"


@pytest.fixture(scope="module")
def hinged(character: Character) -> Character:
    """The synthetic character with knees and elbows declared hinges (for the graph only, not MuJoCo)."""
    dofs = list(character.joint_dofs)
    axes = character.hinge_axes.clone()
    for b, name in enumerate(character.body_names):
        if "knee" in name or "elbow" in name:
            dofs[b] = "hinge"
            axes[b] = torch.nn.functional.normalize(torch.tensor([1.0, 0.3 * (b % 3), -0.2]), dim=0)
    return dataclasses.replace(character, joint_dofs=dofs, hinge_axes=axes)


def small_policy(character: Character, reference: Reference, seed: int = 0) -> Policy:
    """A 2 x 64 policy with random weights and the reference's normaliser."""
    torch.manual_seed(seed)
    stats = fit_stats(reference, character)
    return Policy(character.num_bodies, character.num_joints, NetConfig(2, 64), stats.state,
                  character.hinge_axes[1:], character.hinge_mask).eval()


def ort_targets(path: Path, sim: BodyState, kin: BodyState) -> tuple[torch.Tensor, torch.Tensor]:
    arrays = [t.float().numpy() for t in (sim.pos, sim.vel, sim.rot, sim.ang, kin.pos, kin.vel, kin.rot, kin.ang)]
    rot, vel = OnnxPolicy(path)(*arrays)
    return torch.from_numpy(rot), torch.from_numpy(vel)


def quat_err(a: torch.Tensor, b: torch.Tensor) -> float:
    """Largest component difference of two quaternion arrays, each pair sign-aligned."""
    return float(torch.minimum((a - b).abs().amax(-1), (a + b).abs().amax(-1)).max())


def random_states(character: Character, n: int, seed: int) -> tuple[BodyState, BodyState]:
    x = example_inputs(character.num_bodies, n, seed)
    return BodyState(*x[:4]), BodyState(*x[4:])


def make_run(character: Character, reference: Reference, path: Path, net: NetConfig | None = None) -> Run:
    """A Run in memory with random networks (2 x 64 unless ``net``), no training."""
    cfg = preset("cpu")
    cfg.policy.net = cfg.world_model.net = net or NetConfig(2, 64)
    cfg.data = ["<synthetic>"]
    torch.manual_seed(0)
    models = build_models(cfg, character, fit_stats(reference, character))
    return Run(path, cfg, character, reference, models, 0, 0)


def load_example():
    """examples/track_with_onnx.py as a module."""
    spec = importlib.util.spec_from_file_location("track_with_onnx", EXAMPLE)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def exported(character: Character, reference: Reference, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The files `supertrack export` writes, for a random policy on the synthetic character."""
    out = tmp_path_factory.mktemp("export") / "policy.onnx"
    export_run(make_run(character, reference, out.parent), out)
    return out


# -- parity ------------------------------------------------------------------------------------
@pytest.mark.parametrize("which", ["balls", "hinges"])
def test_parity_on_random_states(which: str, character: Character, hinged: Character, reference: Reference,
                                 tmp_path: Path):
    """On random states ONNX Runtime gives PyTorch's targets to 1e-4, with and without hinge joints, at any batch."""
    char = character if which == "balls" else hinged
    pol = small_policy(char, reference)
    path = tmp_path / "p.onnx"
    write_policy(pol, char, path)
    for n in (1, 7, 64):
        sim, kin = random_states(char, n, seed=n)
        want_rot, want_vel = reference_targets(pol, char, sim, kin)
        rot, vel = ort_targets(path, sim, kin)
        assert rot.shape == (n, char.num_joints, 4) and vel.shape == (n, char.num_joints, 3)
        assert quat_err(rot, want_rot) < 1e-4
        assert float((vel - want_vel).abs().max()) < 1e-4
        with torch.no_grad():  # the module itself, in PyTorch, is the same function
            mod_rot, mod_vel = ExportedPolicy(pol, char)(*(getattr(s, f) for s in (sim, kin)
                                                           for f in ("pos", "vel", "rot", "ang")))
        assert quat_err(mod_rot, want_rot) < 1e-5 and float((mod_vel - want_vel).abs().max()) < 1e-5


def test_hinge_targets_turn_about_the_axis(hinged: Character, reference: Reference, tmp_path: Path):
    """For a hinge joint the exported target velocity lies along its axis (joint_targets' projection)."""
    pol = small_policy(hinged, reference)
    path = tmp_path / "p.onnx"
    write_policy(pol, hinged, path)
    sim, kin = random_states(hinged, 16, seed=3)
    _, vel = ort_targets(path, sim, kin)
    mask = hinged.hinge_mask
    axes = hinged.hinge_axes[1:][mask]
    v = vel[:, mask]
    along = (v * axes).sum(-1, keepdim=True) * axes
    assert float((v - along).abs().max()) < 1e-5 and float(v.abs().max()) > 1e-2


def test_parity_on_recorded_gym_states(character: Character, reference: Reference, tmp_path: Path):
    """On states a gym recorded, ONNX Runtime gives the targets the gym applied (reference k_rot) to 1e-4."""
    pol = small_policy(character, reference)
    path = tmp_path / "p.onnx"
    write_policy(pol, character, path)
    shard = GymShard(character, reference, GymConfig(characters=6, threads=1), 6, seed=1)
    sims, kins, rots, vels = [], [], [], []
    with torch.no_grad():
        for _ in range(40):
            nxt = shard.kinematic(1)
            sims.append(shard.sim.map(torch.clone))
            kins.append(nxt.kin)
            offsets = mask_hinges(pol(shard.sim, nxt.kin), character.hinge_axes[1:], character.hinge_mask)
            rots.append(pd_targets(offsets, nxt.joint_rot, ALPHA))
            vels.append(nxt.joint_vel)
            shard.step(pol)
    sim, kin = BodyState.cat(sims), BodyState.cat(kins)
    rot, vel = ort_targets(path, sim, kin)
    assert quat_err(rot, torch.cat(rots)) < 1e-4
    assert float((vel - torch.cat(vels)).abs().max()) < 1e-4


def test_int8_runs_and_is_close(character: Character, reference: Reference, tmp_path: Path):
    """The int8 file runs in ONNX Runtime, is smaller, and its targets on reference states are near fp32's."""
    pol = small_policy(character, reference)
    write_policy(pol, character, tmp_path / "fp32.onnx")
    write_policy(pol, character, tmp_path / "int8.onnx", precision="int8")
    idx = torch.arange(0, reference.num_frames - 1, 3)
    sim, kin = reference.state[idx], reference.state[idx + 1]
    want_rot, want_vel = reference_targets(pol, character, sim, kin)
    rot, vel = ort_targets(tmp_path / "int8.onnx", sim, kin)
    assert quat_err(rot, want_rot) < 0.03  # quaternion components, about 2 degrees at most
    assert float((vel - want_vel).abs().max()) < 1e-4  # target velocities do not go through the network
    assert (tmp_path / "int8.onnx").stat().st_size < (tmp_path / "fp32.onnx").stat().st_size


def test_unknown_precision_is_refused(character: Character, reference: Reference, tmp_path: Path):
    """bf16 (no ONNX Runtime CPU kernel) and other names are refused with the known ones listed."""
    from supertrack.errors import SupertrackError

    with pytest.raises(SupertrackError, match="fp32"):
        write_policy(small_policy(character, reference), character, tmp_path / "p.onnx", precision="bf16")


@pytest.mark.parametrize("setting, value, message", [
    ("targets", "absolute", "export takes policies of offset targets.*gym.targets=absolute"),
    ("terrain", "rough", "sees the heights of rough ground and the roots' drift"),
    ("drift_on_flat", True, "sees the roots' drift on flat ground.*gym.drift_on_flat")])
def test_a_run_the_graph_has_no_inputs_or_outputs_for_is_refused(character: Character, reference: Reference,
                                                                 tmp_path: Path, setting: str, value, message: str):
    """The graph builds exp(alpha/2 o) (x) k from Local(S) and Local(K) only: a gym.targets=absolute run (the paper's
    comparison setting), one of rough ground and one with the drift on flat ground (both see the roots' drift, §4.2)
    are refused with the reason, and nothing is written."""
    from supertrack.errors import SupertrackError

    run = make_run(character, reference, tmp_path)
    if setting == "terrain":
        run.config.gym.terrain.kind = value
    else:
        setattr(run.config.gym, setting, value)
    with pytest.raises(SupertrackError, match=message):
        export_run(run, tmp_path / "out" / "p.onnx")
    assert not (tmp_path / "out").exists()


# -- the sidecar and the files beside the .onnx -----------------------------------------------
def test_sidecar_lists_names_in_order(exported: Path, character: Character):
    """The sidecar lists bodies, joints (body j+1 to its parent), inputs, outputs, rates and gains in order."""
    meta = json.loads(exported.with_suffix(".json").read_text())
    assert meta["bodies"] == character.body_names
    assert meta["joint_names"] == character.body_names[1:]
    assert [j["name"] for j in meta["joints"]] == character.body_names[1:]
    assert [j["parent"] for j in meta["joints"]] == [character.body_names[p] for p in character.body_parents[1:]]
    assert [j["type"] for j in meta["joints"]] == character.joint_dofs[1:]
    assert [j["kp"] for j in meta["joints"]] == pytest.approx(character.kp[1:].tolist())
    assert [i["name"] for i in meta["inputs"]] == list(INPUTS)
    assert [o["name"] for o in meta["outputs"]] == ["target_rot", "target_vel"]
    b, j = character.num_bodies, character.num_joints
    assert meta["inputs"][2]["shape"] == ["batch", b, 4] and meta["outputs"][0]["shape"] == ["batch", j, 4]
    assert (meta["control_rate_hz"], meta["physics_rate_hz"], meta["substeps"]) == (60.0, 240.0, 4)
    assert meta["head_body"] == character.head and meta["precision"] == "fp32"
    assert meta["parity_vs_pytorch"]["reference_frames"]["target_rot"] < 1e-4
    for name in (meta["reference"], meta["mjcf"]):
        assert (exported.parent / name).exists()
    sess = OnnxPolicy(exported).session
    assert [i.name for i in sess.get_inputs()] == list(INPUTS)
    assert sess.get_inputs()[0].shape[1:] == [b, 3]


def test_reference_npz_holds_the_reference(exported: Path, character: Character, reference: Reference):
    """reference.npz holds the reference states, clip table and per-frame MuJoCo coordinates that reproduce them."""
    with np.load(exported.parent / "reference.npz") as f:
        ref = {k: f[k] for k in f.files}
    np.testing.assert_array_equal(ref["state"], reference.state.flat().numpy())
    np.testing.assert_array_equal(ref["clip_len"], reference.clip_len.numpy())
    assert ref["cyclic"].tolist() == reference.cyclic.tolist() and float(ref["fps"]) == reference.fps
    states = Kinematics(character).body_states(torch.from_numpy(ref["qpos"]), torch.from_numpy(ref["qvel"]))
    assert float((states.pos - reference.state.pos).abs().max()) < 1e-5
    assert float((states.ang - reference.state.ang).abs().max()) < 1e-4


# -- no torch ----------------------------------------------------------------------------------
def test_runtime_imports_without_torch():
    """supertrack.export.runtime imports in a Python where torch cannot be imported."""
    code = "import sys; sys.modules['torch'] = None; import supertrack.export.runtime as r; print(r.OnnxPolicy)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert out.returncode == 0, out.stderr


def test_example_tracks_without_torch(exported: Path):
    """The example runs episodes with ONNX Runtime and MuJoCo in a Python where torch cannot be imported."""
    code = (f"import sys, runpy; sys.modules['torch'] = None; sys.argv = ['x', {str(exported)!r}, '--episodes', '3', "
            f"'--max-seconds', '1']; runpy.run_path({str(EXAMPLE)!r}, run_name='__main__')")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert result["episodes"] == 3 and 0.0 < result["normalized_episode_length"] <= 60 / 512


# -- the example's MuJoCo helpers against the gym ---------------------------------------------
def random_q(character: Character, n: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Random joint coordinates ``[n, nq]``, ``[n, nv]`` of a character."""
    g = torch.Generator().manual_seed(seed)
    kin = Kinematics(character)
    lay = kin.layout
    qpos = torch.zeros(n, lay.nq, dtype=torch.float64)
    qvel = torch.randn(n, lay.nv, generator=g, dtype=torch.float64)
    qpos[:, 0:3] = torch.randn(n, 3, generator=g, dtype=torch.float64) + torch.tensor([0.0, 0.0, 1.0])
    for b, dof in enumerate(character.joint_dofs):
        a = lay.qpos_adr[b]
        if dof in ("free", "ball"):
            off = 3 if dof == "free" else 0
            qpos[:, a + off: a + off + 4] = quat_normalize(torch.randn(n, 4, generator=g, dtype=torch.float64))
        else:
            qpos[:, a] = torch.rand(n, generator=g, dtype=torch.float64) * 2.0 - 1.0
    return qpos, qvel


@pytest.fixture(params=["synthetic", "deepmimic_synthetic", "deepmimic_walk"])
def any_character(request, character: Character, reference: Reference,
                  monkeypatch: pytest.MonkeyPatch) -> tuple[Character, Reference]:
    """The synthetic character (ball joints), the DeepMimic humanoid (hinges) on a synthetic motion,
    and, where the shared data is, on its walk."""
    if request.param == "synthetic":
        return character, reference
    if request.param == "deepmimic_synthetic":
        return request.getfixturevalue("hinged_humanoid")
    return deepmimic_walk(monkeypatch)


def sidecar_of(char: Character) -> dict:
    """The sidecar fields the example reads, as `supertrack export` writes them."""
    from supertrack.export.sidecar import sidecar

    pol = Policy(char.num_bodies, char.num_joints, NetConfig(1, 8), Normalizer.empty(16 * char.num_bodies + 3),
                 char.hinge_axes[1:], char.hinge_mask)
    return sidecar(char, pol, precision="fp32", control_hz=60.0, physics_hz=240.0, substeps=4, target_velocity=True,
                   fall_height=0.25, min_frames=48, onnx_file="p.onnx")


def test_example_reads_body_states_like_kinematics(any_character: tuple[Character, Reference]):
    """The example's MuJoCo state reading gives Kinematics.body_states of the same qpos/qvel to 1e-6."""
    ex = load_example()
    char, _ = any_character
    model = mujoco.MjModel.from_xml_string(char.mjcf)
    helper = ex.Character(model, sidecar_of(char))
    data = mujoco.MjData(model)
    qpos, qvel = random_q(char, 5, seed=2)
    want = Kinematics(char).body_states(qpos, qvel)
    for i in range(5):
        data.qpos[:] = qpos[i].numpy()
        data.qvel[:] = qvel[i].numpy()
        got = torch.from_numpy(helper.read_state(data))
        assert float((got - want[i].flat()).abs().max()) < 1e-6


def test_example_applies_targets_like_the_gym(any_character: tuple[Character, Reference]):
    """The example writes the same qpos_spring and qfrc_applied as GymShard.apply_targets for the same targets."""
    ex = load_example()
    char, ref = any_character
    n, j = 3, char.num_joints
    g = torch.Generator().manual_seed(4)
    rot = quat_normalize(torch.randn(n, j, 4, generator=g))
    axes = char.hinge_axes[1:].expand(n, j, 3)
    rot = torch.where(char.hinge_mask[:, None], quat_from_axis_angle(axes, torch.rand(n, j, generator=g) * 2 - 1), rot)
    vel = torch.randn(n, j, 3, generator=g)
    shard = GymShard(char, ref, GymConfig(characters=n, threads=1), n, seed=0)
    shard.apply_targets(rot, vel)
    for i in range(n):
        model = mujoco.MjModel.from_xml_string(char.mjcf)
        data = mujoco.MjData(model)
        ex.Character(model, sidecar_of(char)).apply_targets(model, data, rot[i].double().numpy(), vel[i].numpy())
        np.testing.assert_allclose(model.qpos_spring[7:], shard.models[i].qpos_spring[7:], atol=1e-6)
        np.testing.assert_allclose(data.qfrc_applied[6:], shard._control[i, 0, 6:], atol=1e-5)


def test_example_resets_like_the_gym(exported: Path, character: Character, reference: Reference):
    """The example's reset at (clip, frame) gives the body states of the gym's reset there, lift included, to 1e-6."""
    ex = load_example()
    meta, ref, model = ex.load_export(exported)
    helper = ex.Character(model, meta)
    shard = GymShard(character, reference, GymConfig(characters=3, threads=1), 3, seed=0)
    frames = torch.tensor([0, 37, 118])
    shard.place(torch.arange(3), torch.zeros(3, dtype=torch.long), frames)
    data = mujoco.MjData(model)
    for i, f in enumerate(frames.tolist()):
        ex.reset(helper, data, ref, 0, f)
        got = torch.from_numpy(helper.read_state(data)).float()
        assert float((got - shard.sim[i].flat()).abs().max()) < 1e-6
        kin = ex.kinematic_state(ref, np.array([0]), np.array([f + 1]))[0]
        want = reference.lookup(torch.tensor([0]), torch.tensor([f + 1])).kin[0].flat()
        np.testing.assert_allclose(kin, want.numpy(), atol=1e-6)


# -- eval-onnx ---------------------------------------------------------------------------------
def test_eval_adapter_reproduces_the_files_targets(exported: Path, character: Character, reference: Reference):
    """The offsets eval-onnx hands the gym rebuild the ONNX file's targets (and PyTorch's) to 1e-4."""
    run = make_run(character, reference, exported.parent)
    adapter = OnnxOffsets(OnnxPolicy(exported), character, ALPHA)
    idx = torch.arange(0, reference.num_frames - 1, 2)
    sim, kin = reference.state[idx], reference.state[idx + 1]
    k_rot = reference.joint_rot[idx + 1]
    rebuilt = pd_targets(mask_hinges(adapter(sim, kin), character.hinge_axes[1:], character.hinge_mask), k_rot)
    want, _ = reference_targets(run.models.policy, character, sim, kin)
    assert quat_err(rebuilt, want) < 1e-4


# -- the command line --------------------------------------------------------------------------
needs_data = pytest.mark.skipif(not SHARED_DATA.exists(), reason="needs the shared motion data")


@needs_data
def test_cli_export_eval_and_bench(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                   capsys: pytest.CaptureFixture[str]):
    """On a DeepMimic run folder: export writes its files, eval-onnx and bench inference end in one JSON line."""
    from supertrack.cli import main
    from supertrack.learn import checkpoint
    from supertrack.learn.config import save_yaml

    threads = torch.get_num_threads()
    char, ref = deepmimic_walk(monkeypatch)
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    run = make_run(char, ref, run_dir, NetConfig(1, 32))
    run.config.data = ["deepmimic:walk"]
    save_yaml(run.config, run_dir / "config.yaml")
    torch.save({"world_model": run.models.world_model.state_dict(), "policy": run.models.policy.state_dict(),
                "iteration": 0, "samples": 0}, run_dir / checkpoint.CHECKPOINT)
    out = tmp_path / "exp" / "policy.onnx"
    try:
        assert main(["export", str(run_dir), "--out", str(out), "--json"]) == 0
        meta = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
        assert meta["bodies"] == char.body_names and out.with_suffix(".json").exists()
        assert main(["eval-onnx", str(out), "--episodes", "2", "--max-seconds", "1", "--json"]) == 0
        result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
        assert result["episodes"] == 2 and result["precision"] == "fp32"
        assert main(["bench", "inference", str(run_dir), "--repeats", "2", "--json"]) == 0
        bench = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
        assert {(r["network"], r["variant"], r["batch"]) for r in bench["rows"]} == {
            (n, v, b) for n in ("trained", "paper") for v in ("torch", "ort_fp32", "ort_int8") for b in (1, 64)}
        assert all(r["max_abs_err_vs_torch"] < 1e-4 for r in bench["rows"] if r["variant"] == "ort_fp32")
        assert bench["cpu"] and bench["threads"] == 1
        assert main(["export", str(run_dir), "--out", str(tmp_path / "x.pt")]) == 2
    finally:
        torch.set_num_threads(threads)
