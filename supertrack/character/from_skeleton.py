"""Build a simulated character from a mocap skeleton (BVH of any layout).

What the builder does, in order:
1. Picks the bodies (:func:`select_joints`): every joint except fixed ones, joints that sit on top
   of their parent (zero offset, e.g. CMU's ``LHipJoint``), and small end chains such as fingers
   (a subtree reaching less than ``min_extent`` from its joint). A dropped joint's rotation still
   counts: the kinematic reference reads the world pose of the kept joints from the full skeleton.
2. Gives each body a role from the tree: the torso runs from the root to the highest leaf (the
   head), the legs to the two lowest leaves, the arms to the rest.
3. Shapes: capsules along the bones, with radii by role (thigh 7 cm, shin 5 cm, upper arm 4.5 cm,
   ...); a branching torso body gets a capsule across its outer children (pelvis between the hips,
   chest between the shoulders) plus one up the spine; the head is a sphere; the foot and toe are
   flat boxes level with the ground in the standing pose (the first frame of the first clip),
   their soles at the foot's lowest point there.
4. Masses from volume, scaled to the total mass (default 70 kg): a uniform density, so the
   proportions follow the shapes. PD gains from the mass each joint carries (see ``GainConfig``).
Joints are 3-DoF ball joints, with a cone limit: the largest rotation the clips show plus 30
degrees (none past 170), or by role when no clips are given.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from supertrack.character.character import Character
from supertrack.character.mjcf import BodySpec, GainConfig, assemble
from supertrack.math.quat import matrix_to_quat, quat_conj, quat_identity, quat_mul, quat_to_matrix
from supertrack.mocap.skeleton import Clip, Skeleton, forward_kinematics

LEG_RADII = (0.07, 0.05)  # thigh, shin (m); the foot and toe are boxes
ARM_RADII = (0.035, 0.04, 0.045)  # hand, forearm, upper arm and above, counted from the hand
TORSO_RADIUS = 0.09
NECK_RADIUS = 0.05
FOOT_WIDTH = 0.09
DEFAULT_END_LENGTH = 0.1  # m, length of a leaf bone whose file gives no end site
LIMITS_DEG = {"torso": 60.0, "neck": 60.0, "head": 60.0, "thigh": 120.0, "shin": 150.0,
              "foot": 60.0, "arm": 170.0, "forearm": 150.0, "hand": 80.0}


def _extents(skel: Skeleton, rest: np.ndarray) -> np.ndarray:
    """``[J]`` largest distance from each joint to any point of its subtree (joints, end sites)."""
    ext = np.zeros(skel.num_joints)
    for j in reversed(range(skel.num_joints)):
        if j in skel.end_sites:
            ext[j] = max(ext[j], float(np.linalg.norm(skel.end_sites[j].numpy())))
        for c in skel.children(j):
            ext[j] = max(ext[j], float(np.linalg.norm(rest[c] - rest[j])) + ext[c])
    return ext


def select_joints(skel: Skeleton, min_offset: float = 0.01, min_extent: float = 0.05) -> list[int]:
    """Skeleton joints that become bodies, in skeleton order (see the module docstring)."""
    rest = skel.rest_positions().double().numpy()
    ext = _extents(skel, rest)
    dropped = set()
    keep = [0]
    for j in range(1, skel.num_joints):
        p = skel.parents[j]
        if p in dropped and 0.0 < ext[p] < min_extent:
            dropped.add(j)  # inside a dropped end chain
            continue
        small_end = 0.0 < ext[j] < min_extent  # a short chain (fingers); zero: no geometry known
        if skel.dofs[j] == "fixed" or float(np.linalg.norm(rest[j] - rest[p])) < min_offset or small_end:
            dropped.add(j)
            continue
        keep.append(j)
    return keep


def _end_point(skel: Skeleton, rest: np.ndarray, j: int) -> np.ndarray:
    """The far end of a leaf bone: its end site, or its furthest descendant joint."""
    pts = [rest[j] + skel.end_sites[j].double().numpy()] if j in skel.end_sites else []
    stack = list(skel.children(j))
    while stack:
        c = stack.pop()
        pts.append(rest[c])
        if c in skel.end_sites:
            pts.append(rest[c] + skel.end_sites[c].double().numpy())
        stack += skel.children(c)
    far = max(pts, key=lambda p: float(np.linalg.norm(p - rest[j]))) if pts else rest[j]
    if np.linalg.norm(far - rest[j]) < 1e-3 and skel.parents[j] >= 0:
        # No end geometry in the file (LaFAN1's end sites are zero): continue the parent's bone.
        bone = rest[j] - rest[skel.parents[j]]
        far = rest[j] + DEFAULT_END_LENGTH * bone / max(float(np.linalg.norm(bone)), 1e-6)
    return far


def _capsule(a: np.ndarray, b: np.ndarray, r: float) -> dict[str, str]:
    if np.linalg.norm(b - a) < 1e-4:
        return {"type": "sphere", "size": f"{r:.4g}", "pos": " ".join(f"{x:.5g}" for x in a)}
    ft = " ".join(f"{x:.5g}" for x in np.concatenate([a, b]))
    return {"type": "capsule", "fromto": ft, "size": f"{r:.4g}"}


class _Tree:
    """The kept bodies as a tree: rest positions (body frames are world-aligned at rest), a
    standing pose (world rotations and positions) for everything that depends on which way is
    up, and roles."""

    def __init__(self, skel: Skeleton, joints: list[int], stand_rot_l: Tensor | None):
        self.skel = skel
        self.joints = joints
        rest_all = skel.rest_positions().double().numpy()
        self.rest = rest_all[joints]  # [B, 3]
        if stand_rot_l is None:
            stand_rot_l = quat_identity((skel.num_joints,), dtype=torch.float64)
        pos_w, rot_w = forward_kinematics(skel, torch.zeros(3, dtype=torch.float64), stand_rot_l.double())
        self.stand_pos = pos_w[joints].numpy()  # [B, 3]
        self.stand_mat = quat_to_matrix(rot_w[joints]).numpy()  # [B, 3, 3] body -> world
        index = {j: b for b, j in enumerate(joints)}
        self.parents = [-1]
        for j in joints[1:]:
            p = skel.parents[j]
            while p not in index:
                p = skel.parents[p]
            self.parents.append(index[p])
        n = len(joints)
        self.children = [[c for c in range(n) if self.parents[c] == b] for b in range(n)]
        leaves = [b for b in range(1, n) if not self.children[b]]
        if len(leaves) < 3:
            raise ValueError("a skeleton needs at least a head and two feet to build a character")
        self.ends = {b: _end_point(skel, rest_all, joints[b]) - self.rest[b] for b in leaves}
        height = {b: self.world(b, self.ends[b])[2] for b in leaves}
        self.head = max(leaves, key=lambda b: height[b])
        self.feet = sorted(leaves, key=lambda b: height[b])[:2]
        self.role = self._roles(leaves)

    def world(self, b: int, v_body: np.ndarray) -> np.ndarray:
        """A point given in body ``b``'s frame, in the standing pose's world frame."""
        return self.stand_pos[b] + self.stand_mat[b] @ v_body

    def path(self, b: int) -> list[int]:
        out = []
        while b >= 0:
            out.append(b)
            b = self.parents[b]
        return out[::-1]

    def _roles(self, leaves: list[int]) -> list[str]:
        role = ["arm"] * len(self.joints)
        torso = self.path(self.head)
        for b in torso:
            role[b] = "torso"
        role[self.head] = "head"
        if len(torso) >= 3:
            role[torso[-2]] = "neck"
        for foot in self.feet:
            chain = [b for b in self.path(foot) if b not in torso]
            for k, b in enumerate(chain):
                role[b] = ("thigh", "shin")[k] if k < 2 else "foot"
        for hand in leaves:
            if hand in self.feet or hand == self.head:
                continue
            chain = [b for b in self.path(hand) if b not in torso][::-1]
            for k, b in enumerate(chain):
                if role[b] == "arm":
                    role[b] = ("hand", "forearm")[k] if k < 2 else "arm"
        return role


def _geoms(tree: _Tree, b: int) -> list[dict[str, str]]:
    """Shapes of body ``b`` in its own frame (which is world-aligned at rest)."""
    o = tree.rest[b]
    kids = [tree.rest[c] - o for c in tree.children[b]]
    role = tree.role[b]
    zero = np.zeros(3)
    if role == "head":
        end = tree.ends[b]
        r = float(np.clip(0.5 * np.linalg.norm(end), 0.1, 0.12))
        return [{"type": "sphere", "size": f"{r:.4g}",
                 "pos": " ".join(f"{x:.5g}" for x in 0.5 * end)}]
    if role == "foot":
        return [_foot_box(tree, b)]
    if role in ("thigh", "shin"):
        r = LEG_RADII[("thigh", "shin").index(role)]
    elif role in ("hand", "forearm", "arm"):
        r = ARM_RADII[("hand", "forearm", "arm").index(role)]
    else:
        r = NECK_RADIUS if role == "neck" else TORSO_RADIUS
    if not kids:
        return [_capsule(zero, tree.ends[b], r)]
    if len(kids) == 1:
        return [_capsule(zero, kids[0], r)]
    # Branching torso body: across its two outermost children, plus up the torso.
    pairs = [(i, k) for i in range(len(kids)) for k in range(i + 1, len(kids))]
    i, k = max(pairs, key=lambda ik: float(np.linalg.norm(kids[ik[0]] - kids[ik[1]])))
    out = [_capsule(kids[i], kids[k], r)]
    up = [c for c in tree.children[b] if tree.role[c] in ("torso", "neck", "head")]
    if up:
        out.append(_capsule(zero, tree.rest[up[0]] - o, r))
    return out


def _foot_box(tree: _Tree, b: int) -> dict[str, str]:
    """A flat box from this foot body's origin to its child (or end), level with the ground in
    the standing pose, its sole at the foot chain's lowest point there."""
    o = tree.rest[b]
    far = tree.rest[tree.children[b][0]] - o if tree.children[b] else tree.ends[b]
    chain, pts = b, [np.zeros(3), far]
    while tree.children[chain]:
        chain = tree.children[chain][0]
        pts.append(tree.rest[chain] - o)
    if chain in tree.ends:
        pts.append(tree.rest[chain] - o + tree.ends[chain])
    mat = tree.stand_mat[b]
    rel_z = [float((mat @ p)[2]) for p in pts]  # heights over the body origin, standing
    fwd = mat @ far
    fwd[2] = 0.0
    fwd = fwd / max(float(np.linalg.norm(fwd)), 1e-6)
    up = np.array([0.0, 0.0, 1.0])
    frame_w = np.stack((fwd, np.cross(up, fwd), up), axis=1)  # box axes in world, columns
    frame_b = mat.T @ frame_w  # box axes in the body frame
    length = float(np.dot(mat @ far, fwd))
    heel = 0.04 if tree.role[tree.parents[b]] == "shin" else 0.0
    sole = min(rel_z) - 0.01
    top = max(max(rel_z) + 0.01, sole + 0.03)
    lo = np.array([-heel, -FOOT_WIDTH / 2, sole])
    hi = np.array([max(length, 0.03), FOOT_WIDTH / 2, top])
    centre = frame_b @ (0.5 * (lo + hi))
    quat = matrix_to_quat(torch.tensor(frame_b)).numpy()
    return {"type": "box", "pos": " ".join(f"{x:.5g}" for x in centre),
            "size": " ".join(f"{x:.4g}" for x in 0.5 * (hi - lo)),
            "quat": " ".join(f"{x:.5g}" for x in quat)}


def joint_limits(
    skel: Skeleton, joints: list[int], parents: list[int], clips: list[Clip]
) -> list[float | None]:
    """Cone limit (degrees) per body from the clips: the largest rotation seen plus 30 degrees,
    none where that reaches 170. ``None`` for the root."""
    worst = np.zeros(len(joints))
    for clip in clips:
        _, rot_w = forward_kinematics(skel, clip.root_pos.double(), clip.rot_l.double())
        rot = rot_w[:, joints]
        local = quat_mul(quat_conj(rot[:, parents[1:]]), rot[:, 1:])
        ang = torch.rad2deg(2 * torch.acos(local[..., 0].abs().clamp(max=1.0))).amax(0).numpy()
        worst[1:] = np.maximum(worst[1:], ang)
    return [None] + [None if a + 30 >= 170 else float(a + 30) for a in worst[1:]]


def build_from_skeleton(
    skel: Skeleton,
    name: str,
    clips: list[Clip] | None = None,
    total_mass: float = 70.0,
    gains: GainConfig | None = None,
) -> Character:
    """A MuJoCo character for ``skel`` (Z up, metres); see the module docstring for the rules.

    ``clips`` (optional) give the standing pose (first frame of the first clip) and the joint
    limits; without them the rest pose stands and limits come from the roles.
    """
    joints = select_joints(skel)
    stand = clips[0].rot_l[0] if clips else None
    tree = _Tree(skel, joints, stand)
    limits = joint_limits(skel, joints, tree.parents, clips) if clips else None
    bodies = []
    for b, j in enumerate(joints):
        p = tree.parents[b]
        pos = tree.rest[b] - (tree.rest[p] if p >= 0 else np.zeros(3))
        if p < 0:
            pos = pos + np.array([0.0, 0.0, 1.0])  # stands above the floor until reset
        limit = LIMITS_DEG.get(tree.role[b], 90.0) if limits is None else limits[b]
        bodies.append(BodySpec(
            name=skel.names[j], parent=p, skeleton_joint=j, pos=pos,
            dof="free" if p < 0 else "ball",
            range_deg=None if p < 0 or limit is None else (0.0, limit),
            geoms=_geoms(tree, b),
        ))
    return assemble(name, bodies, head=tree.head, total_mass=total_mass, gains=gains)
