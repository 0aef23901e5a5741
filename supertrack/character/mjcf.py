"""Write a character as MJCF, and set its PD gains from the mass each joint carries.

Both builders (from a mocap skeleton, and the DeepMimic humanoid) describe the character as a list
of :class:`BodySpec`; :func:`assemble` turns that into a :class:`Character` with readable XML.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import mujoco
import numpy as np
import torch

from supertrack.character.character import Character

PHYSICS_DT = 1.0 / 240.0


@dataclass
class GainConfig:
    """PD gains: ``kp = per_total_kg * total_mass + per_carried_kg * carried_mass`` (N m / rad).

    ``carried_mass`` is the mass of the bodies the joint moves (its subtree). ``kd = kp * kd_ratio``.
    ``kp`` is capped so that ``kp / I <= stability * (1/dt)^2`` with ``I`` the joint's own inertia at
    rest, which keeps light end bodies (hands, toes) stable at 240 Hz.
    """

    per_total_kg: float = 5.0
    per_carried_kg: float = 25.0
    kd_ratio: float = 0.1
    stability: float = 0.3


@dataclass
class BodySpec:
    """One body of a character.

    Fields: ``pos [3]`` and ``quat [4]`` in the parent's frame; ``dof`` 'free', 'ball' or 'hinge';
    ``axis [3]`` for hinges; ``range_deg`` joint limit (ball: max angle of the cone; hinge:
    (low, high)); ``geoms``: MJCF attribute dicts (``type``, ``size``, ``fromto``/``pos``...).
    """

    name: str
    parent: int
    skeleton_joint: int
    pos: np.ndarray
    quat: np.ndarray = field(default_factory=lambda: np.array([1.0, 0.0, 0.0, 0.0]))
    dof: str = "ball"
    axis: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 1.0]))
    range_deg: tuple[float, float] | None = None
    geoms: list[dict[str, str]] = field(default_factory=list)


def _vec(v) -> str:
    return " ".join(f"{float(x):.6g}" for x in v)


def write_mjcf(
    name: str, bodies: list[BodySpec], kp: np.ndarray, kd: np.ndarray, density: float
) -> str:
    """MJCF text of one character on a ground plane, physics at 240 Hz.

    Collision: character geoms touch the ground only (no self-collision), so a gym can hold many
    characters per MuJoCo model without them touching each other.
    """
    children: dict[int, list[int]] = {}
    for i, b in enumerate(bodies):
        children.setdefault(b.parent, []).append(i)

    def body_xml(i: int, depth: int) -> list[str]:
        b = bodies[i]
        pad = "  " * depth
        lines = [f'{pad}<body name="{b.name}" pos="{_vec(b.pos)}" quat="{_vec(b.quat)}">']
        if b.dof == "free":
            lines.append(f'{pad}  <freejoint name="{b.name}"/>')
        else:
            attrs = f'name="{b.name}" type="{b.dof}" stiffness="{kp[i]:.4g}" damping="{kd[i]:.4g}"'
            if b.dof == "hinge":
                attrs += f' axis="{_vec(b.axis)}"'
            if b.range_deg is not None:
                attrs += f' range="{b.range_deg[0]:.4g} {b.range_deg[1]:.4g}"'
            lines.append(f"{pad}  <joint {attrs}/>")
        for g in b.geoms:
            attrs = " ".join(f'{k}="{v}"' for k, v in g.items())
            lines.append(f"{pad}  <geom {attrs}/>")
        for c in children.get(i, []):
            lines += body_xml(c, depth + 1)
        lines.append(f"{pad}</body>")
        return lines

    body_lines = "\n".join(body_xml(0, 2))
    return f"""<mujoco model="{name}">
  <compiler angle="degree" autolimits="true"/>
  <option timestep="{PHYSICS_DT:.9f}" integrator="implicitfast" iterations="20" ls_iterations="10"/>
  <default>
    <joint armature="0.01" limited="auto"/>
    <geom contype="2" conaffinity="1" condim="3" friction="1 0.05 0.01" density="{density:.6g}"
          rgba="0.75 0.6 0.45 1"/>
  </default>
  <worldbody>
    <light pos="0 0 4" dir="0 0 -1" directional="true"/>
    <geom name="floor" type="plane" size="0 0 1" contype="1" conaffinity="2" rgba="0.8 0.8 0.8 1"/>
{body_lines}
  </worldbody>
</mujoco>
"""


def pd_gains(model: mujoco.MjModel, gains: GainConfig) -> tuple[np.ndarray, np.ndarray]:
    """``kp [B]``, ``kd [B]`` per body (root 0) from the compiled model's masses."""
    nbody = model.nbody - 1  # MuJoCo body 0 is the world
    total = float(model.body_subtreemass[1])
    kp = np.zeros(nbody)
    for b in range(1, nbody):
        jnt = model.body_jntadr[b + 1]
        carried = float(model.body_subtreemass[b + 1])
        k = gains.per_total_kg * total + gains.per_carried_kg * carried
        dof = model.jnt_dofadr[jnt]
        ndof = 3 if model.jnt_type[jnt] == mujoco.mjtJoint.mjJNT_BALL else 1
        inertia = float(np.min(model.dof_M0[dof : dof + ndof]))
        kp[b] = min(k, gains.stability * inertia / PHYSICS_DT**2)
    return kp, kp * gains.kd_ratio


def _depth_first(bodies: list[BodySpec], head: int) -> tuple[list[BodySpec], int]:
    """Reorder bodies depth-first from the root (MuJoCo's order), remapping parents and ``head``."""
    order: list[int] = []
    stack = [0]
    while stack:
        i = stack.pop()
        order.append(i)
        stack += reversed([k for k, b in enumerate(bodies) if b.parent == i])
    new_index = {old: new for new, old in enumerate(order)}
    out = []
    for old in order:
        b = bodies[old]
        parent = new_index[b.parent] if b.parent >= 0 else -1
        out.append(BodySpec(**{**b.__dict__, "parent": parent}))
    return out, new_index[head]


def assemble(
    name: str,
    bodies: list[BodySpec],
    head: int,
    total_mass: float,
    gains: GainConfig | None = None,
) -> Character:
    """Build the :class:`Character`: pick the density that gives ``total_mass``, then the gains.

    Bodies are put in depth-first order first, which is MuJoCo's body order.
    """
    gains = gains or GainConfig()
    bodies, head = _depth_first(bodies, head)
    zeros = np.zeros(len(bodies))
    probe = mujoco.MjModel.from_xml_string(write_mjcf(name, bodies, zeros, zeros, 1000.0))
    density = 1000.0 * total_mass / float(probe.body_subtreemass[1])
    xml = write_mjcf(name, bodies, zeros, zeros, density)
    kp, kd = pd_gains(mujoco.MjModel.from_xml_string(xml), gains)
    xml = write_mjcf(name, bodies, kp, kd, density)
    f32 = torch.float32
    return Character(
        name=name,
        mjcf=xml,
        body_names=[b.name for b in bodies],
        body_parents=[b.parent for b in bodies],
        skeleton_joints=[b.skeleton_joint for b in bodies],
        joint_dofs=[b.dof for b in bodies],
        hinge_axes=torch.tensor(np.stack([b.axis for b in bodies]), dtype=f32),
        body_pos=torch.tensor(np.stack([b.pos for b in bodies]), dtype=f32),
        body_quat=torch.tensor(np.stack([b.quat for b in bodies]), dtype=f32),
        kp=torch.tensor(kp, dtype=f32),
        kd=torch.tensor(kd, dtype=f32),
        head=head,
        mass=total_mass,
    )
