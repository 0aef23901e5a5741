"""The survival and training figures are written as PNG files."""

from __future__ import annotations

import json

from PIL import Image

from supertrack.eval.plots import plot_survival, plot_training


def test_survival_png_is_written(tmp_path):
    """plot_survival writes a PNG image from an evaluation's curve."""
    res = {"survival_curve": [1.0, 1.0, 0.5, 0.25], "survival_curve_dt_s": 0.1, "episodes": 4}
    path = plot_survival({"trained": res, "zero": {**res, "survival_curve": [1.0, 0.0, 0.0, 0.0]}},
                         tmp_path / "survival.png")
    assert Image.open(path).size[0] > 100


def test_training_png_from_metrics(tmp_path):
    """plot_training reads metrics.jsonl rows and writes a PNG."""
    rows = [{"iteration": i, "seconds": 10.0 * i, "normalized_episode_length": 0.1 + 0.01 * i,
             "world_model/pos": 1.0 / (i + 1), "policy/lpos": 2.0 / (i + 1)} for i in range(1, 6)]
    metrics = tmp_path / "metrics.jsonl"
    metrics.write_text("\n".join(json.dumps(r) for r in rows) + "\n")
    path = plot_training(metrics, tmp_path / "training.png")
    assert Image.open(path).size[0] > 100
