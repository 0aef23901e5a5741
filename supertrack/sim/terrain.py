"""Rough ground for the paper's §4.2: a seeded heightfield made with numpy, its MuJoCo ``hfield``,
and the exact ground height under any point.

The heights are white noise smoothed to a chosen ``wavelength`` (a Gaussian filter in the
frequency domain, so the bumps are about that wide), shifted to mean zero and scaled so that the
highest bump or deepest dip is ``amplitude``. They sample a square of side ``size`` centred on the
origin every ``cell`` metres; ``heights[r, c]`` lies at ``x = -size/2 + c * cell``,
``y = -size/2 + r * cell``. With ``flat_share`` above 0, that share of the ground is left level
(height 0): a second smoothed noise, about ``patch`` metres wide, picks the level patches, and the
bumps fade in over the next tenth of the area around them (a narrow band: a patch's edge can rise
more steeply than the bumps do), so that one run trains on both. The
field is periodic (the filter works on the torus; the last row and column repeat the first), so
copies of it side by side join without a seam: the ground is ``tiles x tiles`` copies of the square
(one heightfield asset, a geom per copy), the centre one at the origin, enough for a minute-long
episode that starts near the origin. Past the last copy there is no ground.

MuJoCo draws and collides a heightfield as two triangles a cell, split along the diagonal from
sample ``(r, c)`` to ``(r + 1, c + 1)``; :func:`height_at` interpolates on those same triangles,
so it is the height that contacts and ``mj_ray`` see, not a bilinear approximation of it.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor, nn

KINDS = ("flat", "rough")


@dataclass
class TerrainConfig:
    """The ground: ``flat`` (MuJoCo's infinite plane, the default) or ``rough`` (a heightfield)."""

    kind: str = "flat"
    amplitude: float = 0.05  # m: the largest height above or below 0
    wavelength: float = 1.0  # m: about how wide a bump is
    size: float = 40.0  # m: side of the square patch, centred on the origin
    cell: float = 0.1  # m between height samples
    seed: int = 0
    tiles: int = 9  # copies of the square along each side (odd: one is centred on the origin)
    # The share of the ground left level (height 0), in patches among the bumps. 0.5 on LaFAN1 walk4 (2 seeds
    # against 2, docs/results.md) lifted survival at 60 s on flat ground and kept the drift's place; 0 for now.
    flat_share: float = 0.0
    patch: float = 3.0  # m: about how wide a level or a rough patch is (with flat_share above 0)

    def validate(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"terrain.kind {self.kind!r} is not one of {list(KINDS)}")
        if self.kind == "flat":
            return
        if not (self.amplitude > 0 and self.wavelength > 0 and self.cell > 0 and self.size >= 4 * self.cell):
            raise ValueError("terrain: amplitude, wavelength and cell must be above 0, and size at least 4 cells "
                             f"(got amplitude {self.amplitude}, wavelength {self.wavelength}, size {self.size}, "
                             f"cell {self.cell})")
        if self.tiles < 1 or self.tiles % 2 == 0:
            raise ValueError(f"terrain.tiles ({self.tiles}) must be odd and at least 1: one copy is centred on the "
                             "origin")
        if not 0.0 <= self.flat_share < 1.0:
            raise ValueError(f"terrain.flat_share ({self.flat_share}) must be at least 0 and below 1: the share "
                             "of the ground left level")
        if self.flat_share > 0 and self.patch < 2 * self.cell:
            raise ValueError(f"terrain.patch ({self.patch} m) must be at least 2 cells ({2 * self.cell} m)")
        if self.wavelength < 2 * self.cell:
            raise ValueError(f"terrain.wavelength ({self.wavelength} m) must be at least 2 cells "
                             f"({2 * self.cell} m): shorter bumps fall between the samples")

    @property
    def samples(self) -> int:
        """Samples along each side."""
        return int(round(self.size / self.cell)) + 1


FLAT_BLEND = 0.1  # the share of the ground over which the bumps fade in around a level patch


def _smoothed(rng: np.random.Generator, period: int, cell: float, wavelength: float) -> np.ndarray:
    """``[period, period]`` white noise smoothed to about ``wavelength`` metres (periodic: the filter works on
    the torus)."""
    noise = rng.standard_normal((period, period))
    k = 2 * np.pi * np.fft.fftfreq(period, d=cell)  # rad / m along each axis
    k2 = k[:, None] ** 2 + k[None, :] ** 2
    sigma = wavelength / (2 * np.pi)  # a Gaussian bump of this standard deviation is ~wavelength wide
    return np.fft.ifft2(np.fft.fft2(noise) * np.exp(-0.5 * k2 * sigma**2)).real


def make_heights(cfg: TerrainConfig) -> np.ndarray:
    """``[S, S]`` heights in metres (``S = cfg.samples``), seeded; zeros for flat ground."""
    cfg.validate()
    n = cfg.samples
    if cfg.kind == "flat":
        return np.zeros((n, n))
    period = n - 1  # samples in one period: the last row and column repeat the first
    smooth = _smoothed(np.random.default_rng(cfg.seed), period, cfg.cell, cfg.wavelength)
    smooth -= smooth.mean()
    if cfg.flat_share > 0:
        patches = _smoothed(np.random.default_rng([cfg.seed, 1]), period, cfg.cell, cfg.patch)
        lo, hi = np.quantile(patches, [cfg.flat_share, min(1.0, cfg.flat_share + FLAT_BLEND)])
        fade = np.clip((patches - lo) / max(hi - lo, 1e-12), 0.0, 1.0)
        smooth *= fade * fade * (3 - 2 * fade)  # 0 on the level patches, 1 on the rough, smooth between
    smooth *= cfg.amplitude / np.abs(smooth).max()
    return np.pad(smooth, ((0, 1), (0, 1)), mode="wrap")


def hfield_xml(heights: np.ndarray, cfg: TerrainConfig, name: str = "terrain") -> tuple[str, str]:
    """``(asset, geoms)``: the MJCF ``<hfield>`` holding ``heights`` and the ``cfg.tiles ** 2``
    ``<geom>`` that place its copies (the centre one named ``name``, the others ``name_i_j``), so that
    the ground at sample ``(r, c)`` is exactly ``heights[r, c]`` (MuJoCo rescales the elevation to
    [0, 1]; the geoms' height and the field's vertical size undo that)."""
    lo, hi = float(heights.min()), float(heights.max())
    span = max(hi - lo, 1e-6)
    half = (heights.shape[1] - 1) * cfg.cell / 2, (heights.shape[0] - 1) * cfg.cell / 2
    # The elevation attribute lists its rows from +y to -y (an image's order), hence the flip.
    elevation = " ".join(f"{v:.7g}" for v in heights[::-1].ravel())
    asset = (f'<hfield name="{name}" nrow="{heights.shape[0]}" ncol="{heights.shape[1]}" '
             f'size="{half[0]:.9g} {half[1]:.9g} {span:.9g} 0.1" elevation="{elevation}"/>')
    step, mid = (heights.shape[1] - 1) * cfg.cell, cfg.tiles // 2
    geoms = []
    for i in range(cfg.tiles):
        for j in range(cfg.tiles):
            label = name if (i, j) == (mid, mid) else f"{name}_{i}_{j}"
            geoms.append(f'<geom name="{label}" type="hfield" hfield="{name}" pos="{(j - mid) * step:.9g} '
                         f'{(i - mid) * step:.9g} {lo:.9g}" contype="1" conaffinity="2" rgba="0.8 0.8 0.8 1"/>')
    return asset, "".join(geoms)


def with_terrain(mjcf: str, cfg: TerrainConfig) -> str:
    """A character's MJCF (see :func:`supertrack.character.mjcf.write_mjcf`) with its ground plane
    replaced by the heightfield of ``cfg`` (kept as it is for flat ground). The field's geom keeps the
    name ``floor``, and the plane's collision classes, so the rest of the code finds the ground as before."""
    if cfg.kind == "flat":
        return mjcf
    root = ET.fromstring(mjcf)
    world = root.find("worldbody")
    floor = world.find("geom[@name='floor']") if world is not None else None
    if floor is None:
        raise ValueError("the MJCF has no geom named 'floor' to replace with the terrain")
    asset_xml, geoms_xml = hfield_xml(make_heights(cfg), cfg, name="floor")
    asset = root.find("asset")
    if asset is None:
        asset = ET.Element("asset")
        root.insert(list(root).index(world), asset)
    asset.append(ET.fromstring(asset_xml))
    index = list(world).index(floor)
    world.remove(floor)
    for k, geom in enumerate(ET.fromstring(f"<g>{geoms_xml}</g>")):
        world.insert(index + k, geom)
    return ET.tostring(root, encoding="unicode")


def height_at(heights: Tensor, cell: float, xy: Tensor) -> Tensor:
    """The ground's height ``[...]`` under the points ``xy`` ``[..., 2]`` (world metres) on the
    heightfield ``heights`` ``[S, S]`` centred on the origin and repeated every ``(S - 1) * cell``
    metres (see the module docstring): MuJoCo's triangles."""
    rows, cols = heights.shape
    g = (xy + torch.tensor([(cols - 1) * cell / 2, (rows - 1) * cell / 2], dtype=xy.dtype, device=xy.device)) / cell
    gx, gy = torch.remainder(g[..., 0], cols - 1), torch.remainder(g[..., 1], rows - 1)
    c0 = gx.floor().clamp(max=cols - 2).long()
    r0 = gy.floor().clamp(max=rows - 2).long()
    u, v = gx - c0, gy - r0  # [0, 1] within the cell, along x and y
    h = heights.to(xy.dtype)
    h00, h10, h01, h11 = h[r0, c0], h[r0, c0 + 1], h[r0 + 1, c0], h[r0 + 1, c0 + 1]
    below = h00 + u * (h10 - h00) + v * (h11 - h10)  # u >= v: the triangle (0,0) (1,0) (1,1)
    above = h00 + v * (h01 - h00) + u * (h11 - h01)  # u < v: the triangle (0,0) (0,1) (1,1)
    return torch.where(u >= v, below, above)


class Ground(nn.Module):
    """The terrain's heights as a module, for the networks that see the ground (paper §4.2): a buffer,
    so it moves and is saved with them. ``ground(xy [..., 2]) -> [...]``: :func:`height_at`."""

    def __init__(self, heights: Tensor, cell: float):
        super().__init__()
        self.register_buffer("heights", heights.detach().float().clone())
        self.cell = cell

    def forward(self, xy: Tensor) -> Tensor:
        return height_at(self.heights, self.cell, xy)

    @staticmethod
    def of(cfg: TerrainConfig) -> Ground | None:
        """The ground of ``cfg``; None on flat ground (heights are then world z)."""
        return None if cfg.kind == "flat" else Ground(torch.tensor(make_heights(cfg)), cfg.cell)

    @staticmethod
    def seen(cfg: TerrainConfig) -> Ground:
        """The ground of ``cfg`` as a network that sees one takes it: the terrain's, or on flat ground
        :meth:`level`'s."""
        return Ground.of(cfg) or Ground.level()

    @staticmethod
    def level() -> Ground:
        """Flat ground as a :class:`Ground` (height 0 everywhere): for networks trained on rough ground."""
        return Ground(torch.zeros(2, 2), 1.0)
