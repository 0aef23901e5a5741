"""Boxes thrown at the character (paper §5.1.7, Fig. 13): the MJCF that gives a character's model its
boxes, and the throw that lands one on a point.

A box is a free body that collides with the character's geoms only (not the ground, not the other
boxes), so a parked or missed box just falls away. A throw starts ``distance`` metres from the
target, level with it, in a given horizontal direction, and flies at ``speed`` m/s horizontally
towards it, with the upward speed that brings it back to the target's height on arrival under
gravity: it reaches the target after ``distance / speed`` seconds.

The paper gives the box's mass and the throw's speed (5 m/s, once a second) but not the box's size,
the distance or the aim; ours are 0.2 m boxes from 2 m away at chest height, aimed at the torso.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass

import torch
from torch import Tensor

GRAVITY = 9.81


@dataclass
class BoxConfig:
    """Thrown boxes: ``mass`` kg each (0: none), cubes of side ``size`` m, ``speed`` m/s from
    ``distance`` m away, one every ``every_s`` seconds."""

    mass: float = 0.0
    size: float = 0.2
    speed: float = 5.0
    distance: float = 2.0
    every_s: float = 1.0
    count: int = 2  # boxes in the model: one in flight and one falling away is enough at 1 a second

    def validate(self) -> None:
        if self.mass < 0 or self.size <= 0 or self.speed <= 0 or self.distance <= 0 or self.every_s <= 0 \
                or self.count < 1:
            raise ValueError(f"boxes: mass >= 0 and size, speed, distance, every_s, count > 0 (got {self})")

    @property
    def flight_s(self) -> float:
        return self.distance / self.speed


def with_boxes(mjcf: str, cfg: BoxConfig) -> str:
    """A character's MJCF with ``cfg.count`` free boxes ``box0, box1, ...`` after its bodies (so the
    character's coordinates stay first in ``qpos``/``qvel``), parked 10 m below the ground."""
    cfg.validate()
    root = ET.fromstring(mjcf)
    world = root.find("worldbody")
    if world is None:
        raise ValueError("the MJCF has no worldbody")
    half = cfg.size / 2
    for i in range(cfg.count):
        body = ET.SubElement(world, "body", name=f"box{i}", pos=f"{3.0 * i:g} 0 -10")
        ET.SubElement(body, "freejoint", name=f"box{i}")
        ET.SubElement(body, "geom", name=f"box{i}", type="box", size=f"{half:g} {half:g} {half:g}",
                      mass=f"{cfg.mass:g}" if cfg.mass > 0 else "1e-6", contype="1", conaffinity="2",
                      rgba="0.9 0.3 0.2 1")
    return ET.tostring(root, encoding="unicode")


def throw(target_w: Tensor, angle: Tensor, cfg: BoxConfig) -> tuple[Tensor, Tensor]:
    """``(start [..., 3], velocity [..., 3])`` of throws at ``target_w`` ``[..., 3]`` coming from the
    horizontal direction ``angle`` ``[...]`` (radians about +z: where the box starts, seen from the
    target); see the module docstring."""
    away = torch.stack((angle.cos(), angle.sin(), torch.zeros_like(angle)), dim=-1)
    start = target_w + cfg.distance * away
    t = cfg.flight_s
    up = torch.zeros_like(away)
    up[..., 2] = 0.5 * GRAVITY * t  # rises and falls back to the target's height in t seconds
    return start, -cfg.speed * away + up


def throw_angles(n: int, gen: torch.Generator) -> Tensor:
    """``[n]`` directions (radians), uniform around the circle, drawn from ``gen``."""
    return (torch.rand(n, generator=gen, dtype=torch.float64) * 2 - 1) * math.pi
