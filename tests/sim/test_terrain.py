"""The rough-ground heightfield: seeded heights of the asked amplitude and smoothness, the MJCF that holds
them, and heights under any point that match what MuJoCo's own ray cast finds."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
import torch

from supertrack.sim.terrain import TerrainConfig, height_at, hfield_xml, make_heights, with_terrain

SMALL = TerrainConfig(kind="rough", amplitude=0.08, wavelength=0.6, size=4.0, cell=0.1, seed=3, tiles=1)


def model_of(heights: np.ndarray, cfg: TerrainConfig) -> tuple[mujoco.MjModel, mujoco.MjData]:
    asset, geom = hfield_xml(heights, cfg)
    m = mujoco.MjModel.from_xml_string(f"<mujoco><asset>{asset}</asset><worldbody>{geom}</worldbody></mujoco>")
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    return m, d


def ray_height(m: mujoco.MjModel, d: mujoco.MjData, x: float, y: float) -> float:
    top = 5.0
    hit = np.zeros(1, np.int32)
    dist = mujoco.mj_ray(m, d, np.array([x, y, top]), np.array([0.0, 0.0, -1.0]), None, 1, -1, hit)
    assert hit[0] == 0, f"the ray at ({x}, {y}) missed the terrain"
    return top - dist


@pytest.mark.parametrize("flat_share", [0.0, 0.5])
def test_heights_match_mujocos_ray_cast_everywhere(flat_share: float):
    """At 300 random points (and at every sample), height_at is the height at which mj_ray meets the field:
    the same triangles, not a bilinear blend of the four samples around a point; with level patches too."""
    cfg = TerrainConfig(**{**SMALL.__dict__, "flat_share": flat_share, "patch": 1.0})
    heights = make_heights(cfg)
    m, d = model_of(heights, cfg)
    rng = np.random.default_rng(0)
    xy = rng.uniform(-1.99, 1.99, size=(300, 2))
    ours = height_at(torch.tensor(heights), cfg.cell, torch.tensor(xy)).numpy()
    theirs = np.array([ray_height(m, d, x, y) for x, y in xy])
    assert np.abs(ours - theirs).max() < 1e-5
    grid = torch.stack(torch.meshgrid(torch.linspace(-2, 2, 41, dtype=torch.float64),
                                      torch.linspace(-2, 2, 41, dtype=torch.float64), indexing="xy"), dim=-1)
    assert torch.allclose(height_at(torch.tensor(heights), cfg.cell, grid), torch.tensor(heights), atol=1e-12)


def test_the_field_repeats_and_its_copies_join_without_a_seam():
    """The last row and column repeat the first; a point a period (the square's side) away has the same height;
    with 3 x 3 copies, rays on the copies beside the centre meet the ground at height_at's height, across the
    seams too; the centre copy is the geom named floor."""
    cfg = TerrainConfig(**{**SMALL.__dict__, "tiles": 3})
    heights = make_heights(cfg)
    assert np.array_equal(heights[0], heights[-1]) and np.array_equal(heights[:, 0], heights[:, -1])
    h = torch.tensor(heights)
    xy = torch.tensor([[0.37, -1.21], [-1.5, 0.8], [1.999, 0.3]], dtype=torch.float64)
    for shift in ([4.0, 0.0], [-4.0, 4.0], [8.0, -12.0]):
        assert torch.allclose(height_at(h, cfg.cell, xy + torch.tensor(shift, dtype=torch.float64)),
                              height_at(h, cfg.cell, xy), atol=1e-9)
    m, d = model_of(heights, cfg)
    assert m.ngeom == 9 and mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "terrain") == 4
    assert np.allclose(m.geom_pos[4], [0.0, 0.0, heights.min()])
    rng = np.random.default_rng(1)
    points = np.concatenate([rng.uniform(-5.9, 5.9, size=(200, 2)), [[2.0, 0.31], [-2.0, 2.0], [1.97, -2.03]]])
    ours = height_at(h, cfg.cell, torch.tensor(points)).numpy()
    top, hit = 5.0, np.zeros(1, np.int32)
    for (x, y), expected in zip(points, ours, strict=True):
        dist = mujoco.mj_ray(m, d, np.array([x, y, top]), np.array([0.0, 0.0, -1.0]), None, 1, -1, hit)
        assert hit[0] >= 0 and top - dist == pytest.approx(expected, abs=1e-5), (x, y)


def test_heights_are_seeded_of_the_amplitude_and_smoothness_asked():
    """The same seed gives the same field and another seed another; the largest |height| is the amplitude and
    the mean is 0; longer wavelengths give gentler slopes at the same amplitude; flat ground is zeros."""
    a, b = make_heights(SMALL), make_heights(SMALL)
    assert np.array_equal(a, b) and a.shape == (41, 41)
    other = make_heights(TerrainConfig(**{**SMALL.__dict__, "seed": 4}))
    assert not np.allclose(a, other)
    assert np.abs(a).max() == pytest.approx(0.08) and abs(a[:-1, :-1].mean()) < 1e-12  # over one period

    def slope(wavelength: float) -> float:
        cfg = TerrainConfig(kind="rough", amplitude=0.05, wavelength=wavelength, size=20.0, cell=0.1, seed=0)
        return float(np.abs(np.diff(make_heights(cfg), axis=1)).mean() / cfg.cell)

    assert slope(2.0) < 0.6 * slope(0.5)
    assert not make_heights(TerrainConfig(size=4.0)).any()


def test_a_share_of_the_ground_is_left_level_and_the_rest_keeps_its_bumps():
    """With flat_share 0.4 that share of one period is exactly 0; where the patches are rough (beyond the fade,
    a tenth of the area) the heights are the field without level patches times one factor; in that tenth they
    lie strictly between (a hard edge has no such band); the largest |height| is still the amplitude; the
    field still repeats; the same seed gives the same patches."""
    base = TerrainConfig(kind="rough", amplitude=0.05, wavelength=0.5, size=20.0, cell=0.1, seed=2)
    cfg = TerrainConfig(**{**base.__dict__, "flat_share": 0.4, "patch": 2.0})
    bumps, h = make_heights(base), make_heights(cfg)
    period = h[:-1, :-1]
    assert (period == 0).mean() == pytest.approx(0.4, abs=1e-3)
    ratio = period / np.where(period == 0, 1.0, bumps[:-1, :-1])
    assert (np.abs(ratio - ratio.max()) < 1e-9).mean() > 0.45  # the rough half, less the fade
    assert np.abs(h).max() == pytest.approx(0.05)
    assert np.array_equal(h[0], h[-1]) and np.array_equal(h[:, 0], h[:, -1])
    fading = (ratio > 1e-9) & (ratio < ratio.max() - 1e-9)
    assert fading.mean() == pytest.approx(0.1, abs=0.01)
    assert np.array_equal(h, make_heights(cfg))


@pytest.mark.parametrize(("change", "message"), [
    ({"kind": "hills"}, "is not one of"),
    ({"amplitude": 0.0}, "must be above 0"),
    ({"wavelength": 0.1}, "at least 2 cells"),
    ({"size": 0.2}, "at least 4 cells"),
    ({"tiles": 2}, "must be odd"),
    ({"flat_share": 1.0}, "below 1"),
    ({"flat_share": -0.1}, "at least 0"),
    ({"flat_share": 0.5, "patch": 0.1}, "patch"),
])
def test_bad_settings_name_what_is_wrong(change: dict, message: str):
    with pytest.raises(ValueError, match=message):
        make_heights(TerrainConfig(**{**SMALL.__dict__, **change}))


def test_a_characters_model_takes_the_terrain_in_place_of_its_plane(character):
    """with_terrain swaps the character's ground plane for the heightfield (still named floor, same collision
    classes), leaves the character as it was, and keeps flat ground's MJCF unchanged."""
    assert with_terrain(character.mjcf, TerrainConfig()) == character.mjcf
    flat = mujoco.MjModel.from_xml_string(character.mjcf)
    m = mujoco.MjModel.from_xml_string(with_terrain(character.mjcf, SMALL))
    floor = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "floor")
    assert m.geom_type[floor] == mujoco.mjtGeom.mjGEOM_HFIELD and m.nhfield == 1
    assert (m.geom_contype[floor], m.geom_conaffinity[floor]) == (1, 2)
    assert (m.nbody, m.nq, m.ngeom) == (flat.nbody, flat.nq, flat.ngeom)
    assert np.allclose(m.body_mass, flat.body_mass)
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    heights = make_heights(SMALL)
    xy = np.array([[0.37, -1.21], [-1.5, 0.8]])
    expected = height_at(torch.tensor(heights), SMALL.cell, torch.tensor(xy)).numpy()
    hit = np.zeros(1, np.int32)
    for (x, y), h in zip(xy, expected, strict=True):
        dist = mujoco.mj_ray(m, d, np.array([x, y, 5.0]), np.array([0.0, 0.0, -1.0]), None, 1, 1, hit)
        assert hit[0] == floor and 5.0 - dist == pytest.approx(h, abs=1e-5)
