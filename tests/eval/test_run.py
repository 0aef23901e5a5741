"""Opening a run folder: which policy weights a run with an average of them (policy.ema) is evaluated with."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from conftest import TINY_TRAIN, synthetic_clip, write_synthetic_deepmimic

from supertrack.cli import main
from supertrack.eval.run import open_run
from supertrack.learn import checkpoint
from supertrack.mocap.bvh import write_bvh
from supertrack.mocap.database import load_database


def test_a_run_with_a_weight_average_is_evaluated_with_it_or_with_the_trained_weights(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]):
    """A run trained with policy.ema opens with the average as its policy; average=False (`eval --raw-policy`)
    opens the trained weights, the checkpoint's ``policy``; the two differ after a few steps."""
    take = write_bvh(synthetic_clip(240), tmp_path / "walk.bvh")
    run = tmp_path / "run"
    assert main(["train", "--data", str(take), "--iterations", "3", "--out", str(run),
                 *[a for s in [*TINY_TRAIN, "policy.ema=0.5"] for a in ("--set", s)]]) == 0
    state = checkpoint.load(run / checkpoint.CHECKPOINT)
    averaged = open_run(run).models.policy.state_dict()
    trained = open_run(run, average=False).models.policy.state_dict()
    assert all(torch.equal(averaged[k], state["policy_ema"][k]) for k in averaged)
    assert all(torch.equal(trained[k], state["policy"][k]) for k in trained)
    assert any(not torch.equal(averaged[k], trained[k]) for k in averaged)
    capsys.readouterr()
    assert main(["eval", str(run), "--raw-policy", "--episodes", "2", "--max-seconds", "1", "--no-plots",
                 "--json"]) == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert 0 < res["normalized_episode_length"] <= 1


def test_the_plots_of_another_checkpoint_or_the_raw_weights_keep_the_runs_own(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]):
    """`eval --checkpoint FILE` and `eval --raw-policy` write plots named after what they evaluated
    (survival_mine.png, survival_raw.png), so survival.png of the run's last checkpoint stays as it was."""
    import shutil

    take = write_bvh(synthetic_clip(240), tmp_path / "walk.bvh")
    run = tmp_path / "run"
    assert main(["train", "--data", str(take), "--iterations", "2", "--out", str(run),
                 *[a for s in TINY_TRAIN for a in ("--set", s)]]) == 0
    shutil.copy(run / checkpoint.CHECKPOINT, tmp_path / "mine.pt")
    evals = ["--episodes", "1", "--max-seconds", "0.5", "--json"]
    pngs = []
    for extra in ([], ["--checkpoint", str(tmp_path / "mine.pt")], ["--raw-policy"]):
        capsys.readouterr()
        assert main(["eval", str(run), *extra, *evals]) == 0
        pngs.append(Path(json.loads(capsys.readouterr().out.strip().splitlines()[-1])["survival_png"]))
        if not extra:
            first = (run / "survival.png").read_bytes()
    assert [p.name for p in pngs] == ["survival.png", "survival_mine.png", "survival_raw.png"]
    assert all(p.parent == run and p.stat().st_size > 0 for p in pngs)
    assert (run / "survival.png").read_bytes() == first


def test_a_run_trained_on_a_bvh_of_deepmimic_data_evaluates_on_deepmimic_files(
        tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch):
    """BVH lists joints depth first, so a DeepMimic clip written as BVH (what `control record` makes) holds
    DeepMimic's joints in another order; `eval --data` on DeepMimic's own files puts their joints in the
    run's order instead of refusing them, and tracks the same motion as the BVH did."""
    motion = write_synthetic_deepmimic(tmp_path / "dm")
    monkeypatch.setenv("SUPERTRACK_DATA_DIR", str(tmp_path / "dm"))
    dm = load_database(str(motion), progress=lambda m: None)
    take = write_bvh(dm.clips[0], tmp_path / "take.bvh")
    bvh_names = load_database(str(take), progress=lambda m: None).skeleton.names
    assert bvh_names != dm.skeleton.names and sorted(bvh_names) == sorted(dm.skeleton.names)
    run = tmp_path / "run"
    assert main(["train", "--data", str(take), "--iterations", "2", "--out", str(run),
                 *[a for s in TINY_TRAIN for a in ("--set", s)]]) == 0
    own, other = open_run(run), open_run(run, str(motion))
    assert other.data_note is not None and "same skeleton" in other.data_note
    a, b = other.reference.state.pos, own.reference.state.pos  # [F, B, 3]; a cyclic clip drops its last frame
    n = min(a.shape[0], b.shape[0])
    assert n >= 80 and torch.allclose(a[:n], b[:n], atol=1e-3)  # the same motion
    capsys.readouterr()
    assert main(["eval", str(run), "--data", str(motion), "--episodes", "2", "--max-seconds", "1", "--no-plots",
                 "--json"]) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["episodes"] == 2
