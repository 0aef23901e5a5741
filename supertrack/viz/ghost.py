"""Where the reference (the ghost) is drawn beside the simulated character.

On flat ground the policy tracks the pose in the character's own frame (the paper's local losses):
nothing pulls the character back onto the mocap's path, so over seconds it drifts and turns away
from it (the demo's walk, upright all the while, leaves the mocap's line within seconds). A ghost
drawn where the mocap is walks out of the picture, or into the camera. Drawn "on the character", it
is moved on the ground onto the simulated root: turned about the vertical by the heading between the
two roots and shifted so that its root is above the simulated one, its heights kept. That shows what
the policy tracks. On rough ground the reference stands on the ground under the mocap's root, and a
policy trained there tracks the mocap's place (it is told the world difference, and episodes end
beyond 1 m or 90 degrees, paper §4.2): there the ghost is drawn where the mocap is. So it is for a
policy trained on flat ground with the drift too (``gym.drift_on_flat``); one trained on rough ground
without it (``gym.drift_on_rough`` off) tracks the pose alone, and gets the ghost on the character.
"""

from __future__ import annotations

import torch
from torch import Tensor

from supertrack.errors import SupertrackError
from supertrack.math.quat import quat_conj, quat_mul, quat_rotate, quat_twist
from supertrack.sim.step import GymConfig, sees_drift
from supertrack.state import BodyState

GHOST_PLACES = ("character", "world")


def default_place(gym: GymConfig) -> str:
    """``world`` where the policy tracks the mocap's place (:func:`~supertrack.sim.step.sees_drift`),
    ``character`` otherwise (see the module docstring)."""
    return "world" if sees_drift(gym) else "character"


def check_place(place: str) -> str:
    if place not in GHOST_PLACES:
        raise SupertrackError(f"ghost place {place!r}: one of {', '.join(GHOST_PLACES)}")
    return place


def heading_between(rot_from: Tensor, rot_to: Tensor) -> Tensor:
    """The rotation about the vertical (+z) nearest to taking ``rot_from`` to ``rot_to``: the twist
    about z of ``rot_to (x) conj(rot_from)`` (:func:`quat_twist`; identity where that rotation has no
    twist to speak of, a half turn about a horizontal axis). ``[..., 4], [..., 4] -> [..., 4]``."""
    up = torch.tensor([0.0, 0.0, 1.0], dtype=rot_to.dtype, device=rot_to.device)
    return quat_twist(quat_mul(rot_to, quat_conj(rot_from)), up)


def on_character(ref: BodyState, sim_root_pos_w: Tensor, sim_root_rot_w: Tensor) -> BodyState:
    """The reference's bodies ``ref`` (``[..., B]``, world) moved on the ground onto the simulated root
    (``pos [..., 3]``, ``rot [..., 4]``, world): turned about the vertical through the reference's root
    by the heading between the roots (:func:`heading_between`), then shifted horizontally so that its
    root is above the simulated root. Heights stay the reference's; a rigid motion, so the pose and
    every distance between bodies are the reference's. ``-> [..., B]``."""
    yaw = heading_between(ref.rot[..., 0, :], sim_root_rot_w)[..., None, :].expand_as(ref.rot)  # [..., B, 4]
    flat = torch.tensor([1.0, 1.0, 0.0], dtype=ref.pos.dtype, device=ref.pos.device)
    from_root = ref.pos - ref.pos[..., :1, :] * flat  # [..., B, 3] about the root's spot on the ground
    pos = quat_rotate(yaw, from_root) + (sim_root_pos_w * flat)[..., None, :]
    return BodyState(pos, quat_rotate(yaw, ref.vel), quat_mul(yaw, ref.rot), quat_rotate(yaw, ref.ang))


def placed(ref: BodyState, sim: BodyState, place: str) -> BodyState:
    """The ghost of reference bodies ``ref`` beside simulated bodies ``sim`` (both ``[..., B]``, world),
    drawn at ``place``: ``world`` (the mocap's place) or ``character`` (:func:`on_character`)."""
    if check_place(place) == "world":
        return ref
    return on_character(ref, sim.pos[..., 0, :], sim.rot[..., 0, :])
