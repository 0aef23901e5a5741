"""`bench control`: the follow figures on worked cases, a controller asked for what its database does follows
it closely with every search timed, and the command prints its figures."""

from __future__ import annotations

import math

import pytest
import torch
from conftest import synthetic_match_config, synthetic_walks

from supertrack.bench.control import _ms, angle_error, bench_control, follow_errors
from supertrack.errors import SupertrackError

SYNTHETIC = synthetic_match_config()
clips = synthetic_walks


def test_follow_errors_on_a_worked_case():
    """Two settled frames of three: velocity (0.3, 0.4) against (0, 0) is 0.5 m/s off and 0.5 m/s too fast;
    (1, 0) against (1, 0) is exact; facings 3.1 against -3.1 rad are 0.083 rad (4.77 deg) apart, not 6.2;
    the unsettled frame (10 m/s off) is left out."""
    vel = torch.tensor([[0.3, 0.4], [1.0, 0.0], [10.0, 0.0]], dtype=torch.float64)
    want = torch.tensor([[0.0, 0.0], [1.0, 0.0], [0.0, 0.0]], dtype=torch.float64)
    yaw = torch.tensor([3.1, 2 * math.pi + 0.2, 0.0], dtype=torch.float64)
    want_yaw = torch.tensor([-3.1, 0.2, 0.0], dtype=torch.float64)
    r = follow_errors(vel, want, yaw, want_yaw, torch.tensor([True, True, False]))
    assert r["velocity_error_m_s"]["mean"] == pytest.approx(0.25)
    assert r["speed_error_m_s"]["mean"] == pytest.approx(0.25)
    assert r["facing_error_deg"]["mean"] == pytest.approx(math.degrees(2 * math.pi - 6.2) / 2, rel=1e-6)
    a, b = torch.tensor(3.1, dtype=torch.float64), torch.tensor(-3.1, dtype=torch.float64)
    assert float(angle_error(a, b)) == pytest.approx(2 * math.pi - 6.2)
    with pytest.raises(SupertrackError, match="no settled frames"):
        follow_errors(vel, want, yaw, want_yaw, torch.zeros(3, dtype=torch.bool))
    assert _ms([i / 1000 for i in range(1, 101)]) == pytest.approx({"median": 50.5, "p99": 99.0, "max": 100.0})


def test_a_controller_asked_for_its_databases_walk_follows_it():
    """The synthetic database walks along -Y at 1 m/s (and a faster copy): asked for exactly that for 4 s, every
    frame after the first second is settled, the controller moves within 0.1 m/s of it and faces within 5 degrees;
    it searched every 10 frames (more where a clip ended), each search timed."""
    want = torch.tensor([0.0, -1.0], dtype=torch.float64), torch.tensor(-math.pi / 2, dtype=torch.float64)
    r = bench_control(clips(), SYNTHETIC, seconds=4.0, search_every=10, settle_s=1.0, player=lambda: want)
    assert r["frames"] == 240 and r["settled_frames"] == 240 - 60
    assert r["velocity_error_m_s"]["mean"] < 0.1 and r["facing_error_deg"]["mean"] < 5.0
    assert r["searches"] >= 24 and r["rows"] == 2 * (240 - 60)
    assert 0 < r["search_ms"]["median"] <= r["search_ms"]["p99"] <= r["search_ms"]["max"]
    assert r["ratio"] > 0 and r["machine"]["threads"] >= 1
    with pytest.raises(SupertrackError, match="--seconds"):
        bench_control(clips(), SYNTHETIC, seconds=0.0)


def test_bench_control_from_the_command_line(tmp_path, capsys):
    from supertrack.cli import main
    from supertrack.mocap.bvh import write_bvh

    for c in clips():
        write_bvh(c, tmp_path / f"{c.name}.bvh")
    assert main(["bench", "control", "--data", str(tmp_path / "*.bvh"), "--seconds", "3", "--joints",
                 "pelvis,l_hip,r_hip,l_ankle,r_ankle", "--json"]) == 0
    out = capsys.readouterr().out
    assert "searches:" in out and "facing error" in out and out.strip().splitlines()[-1].startswith("{")
