"""Inertialisation: at the jump the offset gives back the old pose, then decays continuously to nothing."""

from __future__ import annotations

import torch

from supertrack.control.inertialize import apply_rotation_offset, decay, rotation_offset
from supertrack.math.quat import quat_angle, quat_normalize


def test_the_offset_returns_the_old_pose_then_decays_to_none():
    """At the jump exp(offset) (x) new = old; the offset then shrinks smoothly (60 steps of 1/60 s are one step of
    1 s: the decay is exact), to under 1% after 1 s with a 0.1 s half-life; from rest, about half is left after
    the half-life (a critically damped spring lags a pure exponential a little)."""
    g = torch.Generator().manual_seed(0)
    old = quat_normalize(torch.randn(5, 4, generator=g, dtype=torch.float64))
    new = quat_normalize(torch.randn(5, 4, generator=g, dtype=torch.float64))
    x = rotation_offset(old, new)
    assert quat_angle(apply_rotation_offset(x, new), old).max() < 1e-6  # (q and -q are one rotation)
    v = torch.zeros_like(x)
    xs, vs = x, v
    for _ in range(60):
        xs, vs = decay(xs, vs, 0.1, 1 / 60)
    x1, v1 = decay(x, v, 0.1, 1.0)
    assert torch.allclose(xs, x1, atol=1e-12) and torch.allclose(vs, v1, atol=1e-12)
    assert (x1.norm(dim=-1) < 0.01 * x.norm(dim=-1)).all()
    half, _ = decay(x, v, 0.1, 0.1)
    ratio = half.norm(dim=-1) / x.norm(dim=-1)
    assert ((ratio > 0.5) & (ratio < 0.9)).all()
    step, _ = decay(x, v, 0.1, 1 / 60)
    assert ((step - x).norm(dim=-1) < 0.05 * x.norm(dim=-1)).all()  # no jump in the first frame
