"""Read BVH motion-capture files into joint offsets, root translations and local quaternions.

The reader keeps the file's own axes and converts lengths to metres; it finds the up axis (Y, as
in most files, or Z) and the length units together from the skeleton's standing height. Rotation
channels listed in the order ``c1 c2 c3`` give the local rotation ``R = R_c1(a1) @ R_c2(a2) @
R_c3(a3)`` (angles in degrees), the standard BVH convention; quaternions are ``(w, x, y, z)``.

Every problem with the input is raised as :class:`supertrack.errors.MocapError` with the file and,
where it has one, the 1-based line number. A problem found at the end of the file (missing
section, too few frames) is reported at the line after the last one.

Position channels on joints other than the root (rare; they would replace that joint's OFFSET for
the frame) are accepted, counted in the frame layout and otherwise ignored: the skeleton keeps
its fixed offsets.
"""

from __future__ import annotations

import io
import os
import re
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from supertrack.errors import MocapError
from supertrack.math.quat import (
    quat_from_axis_angle,
    quat_identity,
    quat_mul,
    quat_normalize,
    quat_to_matrix,
    quat_unroll,
)

UNIT_SCALES: dict[str, float] = {"m": 1.0, "cm": 0.01, "cmu": 0.056444, "inch": 0.0254}

# Standing height of the skeleton in file units -> unit name (inclusive ranges).
_HEIGHT_RANGES: tuple[tuple[float, float, str], ...] = (
    (1.0, 2.5, "m"),
    (20.0, 45.0, "cmu"),
    (50.0, 95.0, "inch"),
    (100.0, 250.0, "cm"),
)

_CHANNELS: dict[str, tuple[str, int]] = {
    "xposition": ("pos", 0),
    "yposition": ("pos", 1),
    "zposition": ("pos", 2),
    "xrotation": ("rot", 0),
    "yrotation": ("rot", 1),
    "zrotation": ("rot", 2),
}
_CANONICAL = {k: k[0].upper() + k[1:] for k in _CHANNELS}

_TOKEN = re.compile(r"[{}]|[^\s{}]+")


@dataclass
class BvhMotion:
    """A BVH take: skeleton (offsets in metres) and per-frame root translation and rotations.

    Shapes: ``offsets_m`` [J, 3]; ``root_pos_m`` [F, 3]; ``rot_l`` [F, J, 4] (w, x, y, z), all
    float64 in the file's axes. ``end_sites_m`` maps a joint index to its first End Site offset [3].
    """

    path: str
    names: list[str]
    parents: list[int]
    offsets_m: np.ndarray
    end_sites_m: dict[int, np.ndarray]
    root_pos_m: np.ndarray
    rot_l: np.ndarray
    fps: float
    units: str
    scale: float
    up: str = "y"  # the file's up axis: "y" or "z"

    @property
    def num_frames(self) -> int:
        """Number of frames F."""
        return int(self.rot_l.shape[0])

    @property
    def num_joints(self) -> int:
        """Number of joints J (End Sites excluded)."""
        return len(self.names)


@dataclass
class _Joint:
    """One joint while parsing: channels as (kind, axis) pairs, in file order."""

    name: str
    parent: int
    line: int
    offset: np.ndarray | None = None
    channels: list[tuple[str, int]] = field(default_factory=list)
    end_site: np.ndarray | None = None


class _Tokens:
    """Whitespace/brace tokens of a list of lines, with 1-based line numbers and one-token peek.

    Tokens are produced lazily, so after the hierarchy and the MOTION header have been consumed,
    ``line`` of the last token tells where the frame data begins.
    """

    def __init__(self, lines: list[str], path: str):
        self.lines = lines
        self.path = path
        self._iter = self._generate()
        self._peeked: tuple[str, int] | None = None
        self.last_line = 0

    def _generate(self) -> Iterator[tuple[str, int]]:
        for i, text in enumerate(self.lines):
            for tok in _TOKEN.findall(text):
                yield tok, i + 1

    @property
    def eof_line(self) -> int:
        """The line after the last line of the file."""
        return len(self.lines) + 1

    def peek(self) -> tuple[str, int] | None:
        """Next (token, line) without consuming it, or None at end of file."""
        if self._peeked is None:
            self._peeked = next(self._iter, None)
        return self._peeked

    def next(self, what: str) -> tuple[str, int]:
        """Consume the next (token, line); at end of file raise, saying ``what`` was expected."""
        tok = self.peek()
        if tok is None:
            raise self.error(f"unexpected end of file: expected {what}", self.eof_line)
        self._peeked = None
        self.last_line = tok[1]
        return tok

    def expect(self, word: str) -> int:
        """Consume the token ``word`` (case-insensitive) and return its line."""
        tok, line = self.next(f"'{word}'")
        if tok.lower() != word.lower():
            raise self.error(f"expected '{word}', got '{tok}'", line)
        return line

    def rest_of_line(self, line: int) -> list[str]:
        """Consume the tokens left on ``line``, stopping before a brace."""
        out: list[str] = []
        while (tok := self.peek()) is not None and tok[1] == line and tok[0] not in "{}":
            out.append(self.next("a name")[0])
        return out

    def error(self, message: str, line: int | None) -> MocapError:
        """A MocapError for this file."""
        return MocapError(message, self.path, line)


def read_bvh(path: str | os.PathLike, units: str | None = None) -> BvhMotion:
    """Read a BVH file.

    ``units`` is one of :data:`UNIT_SCALES` (file lengths are then multiplied by its scale to get
    metres) or None to detect it from the skeleton's height; the up axis is detected with it (see
    :func:`_detect_units`). Raises MocapError on any problem with the file.
    """
    spath = os.fspath(path)
    if units is not None and units not in UNIT_SCALES:
        raise MocapError(f"unknown units '{units}'; known: {', '.join(UNIT_SCALES)}", spath)
    lines = _read_lines(spath)
    toks = _Tokens(lines, spath)
    joints = _parse_hierarchy(toks)
    num_frames, frame_time = _parse_motion_header(toks)
    data = _parse_frames(lines, toks.last_line, num_frames, _num_channels(joints), spath)
    rot = _joint_rotations(joints, data)
    units, up = _detect_units(joints, rot[0] if len(rot) else None, spath, units)
    return _build(spath, joints, data, rot, frame_time, units, up)


def _read_lines(path: str) -> list[str]:
    """All lines of the file (any line ending); MocapError if it cannot be read or is empty."""
    try:
        with open(path, encoding="utf-8", errors="replace") as f:
            text = f.read()
    except OSError as exc:
        reason = exc.strerror or type(exc).__name__
        raise MocapError(f"cannot read BVH file: {reason}", path) from None
    if not text.strip():
        raise MocapError("empty file (expected a BVH HIERARCHY)", path)
    return text.splitlines()


# ----------------------------------------------------------------------------- hierarchy


def _parse_hierarchy(toks: _Tokens) -> list[_Joint]:
    """Parse ``HIERARCHY ROOT ...`` up to (not including) MOTION; joints in file order."""
    tok, line = toks.next("HIERARCHY")
    if tok.upper() != "HIERARCHY":
        raise toks.error(f"missing HIERARCHY: file starts with '{tok}'", line)
    tok, line = toks.next("ROOT")
    if tok.upper() != "ROOT":
        raise toks.error(f"expected ROOT after HIERARCHY, got '{tok}'", line)
    joints: list[_Joint] = []
    _parse_joint(toks, joints, parent=-1, line=line)
    nxt = toks.peek()
    if nxt is None:
        raise toks.error("missing MOTION section", toks.eof_line)
    if nxt[0] == "}":
        raise toks.error("unbalanced braces: '}' with no matching '{'", nxt[1])
    if nxt[0].upper() == "ROOT":
        raise toks.error("several ROOT joints are not supported", nxt[1])
    return joints


def _parse_joint(toks: _Tokens, joints: list[_Joint], parent: int, line: int) -> None:
    """Parse one ROOT/JOINT (its keyword already consumed) and its children into ``joints``."""
    name = " ".join(toks.rest_of_line(line))
    if not name:
        raise toks.error("joint without a name", line)
    joint = _Joint(name=name, parent=parent, line=line)
    index = len(joints)
    joints.append(joint)
    _open_brace(toks, name)
    while True:
        tok, tline = toks.next(f"'}}' closing joint '{name}'")
        word = tok.upper()
        if tok == "}":
            break
        if word == "OFFSET":
            if joint.offset is not None:
                raise toks.error(f"second OFFSET for joint '{name}'", tline)
            joint.offset = _parse_offset(toks, tline)
        elif word == "CHANNELS":
            if joint.channels:
                raise toks.error(f"second CHANNELS for joint '{name}'", tline)
            joint.channels = _parse_channels(toks, tline)
        elif word == "JOINT":
            _parse_joint(toks, joints, parent=index, line=tline)
        elif word == "END":
            site = _parse_end_site(toks, tline)
            if joint.end_site is None:
                joint.end_site = site
        else:
            raise toks.error(_unexpected(tok, f"inside joint '{name}'"), tline)
    if joint.offset is None:
        raise toks.error(f"joint '{name}' has no OFFSET", line)


def _unexpected(tok: str, where: str) -> str:
    """Message for a token that does not belong where it was found."""
    if tok.upper() == "MOTION":
        return f"unbalanced braces: MOTION reached {where} (missing '}}')"
    return f"unexpected '{tok}' {where}"


def _open_brace(toks: _Tokens, name: str) -> None:
    """Consume the '{' opening a block."""
    tok, line = toks.next(f"'{{' opening '{name}'")
    if tok != "{":
        raise toks.error(f"expected '{{' after '{name}', got '{tok}'", line)


def _parse_offset(toks: _Tokens, line: int) -> np.ndarray:
    """Three numbers after OFFSET, on the OFFSET line. Returns [3] float64."""
    vals = toks.rest_of_line(line)
    if len(vals) != 3:
        raise toks.error(f"malformed OFFSET: expected 3 numbers, got {len(vals)}", line)
    try:
        out = np.array([float(v) for v in vals], dtype=np.float64)
    except ValueError:
        raise toks.error(f"malformed OFFSET: non-numeric value in {' '.join(vals)}", line) from None
    if not np.all(np.isfinite(out)):
        raise toks.error("malformed OFFSET: value is NaN or infinite", line)
    return out


def _parse_channels(toks: _Tokens, line: int) -> list[tuple[str, int]]:
    """``CHANNELS n name...``: list of (kind 'pos'|'rot', axis 0..2) in file order."""
    tok, nline = toks.next("the channel count")
    try:
        count = int(tok)
    except ValueError:
        raise toks.error(f"CHANNELS count is not an integer: '{tok}'", nline) from None
    if not 0 <= count <= 6:
        raise toks.error(f"CHANNELS count must be 0 to 6, got {count}", nline)
    out: list[tuple[str, int]] = []
    for _ in range(count):
        name, _ = toks.next(f"{count} channel names")
        chan = _CHANNELS.get(name.lower())
        if chan is None:
            known = ", ".join(_CANONICAL.values())
            raise toks.error(f"unknown channel '{name}' (known: {known})", line)
        if chan in out:
            raise toks.error(f"channel '{name}' listed twice", line)
        out.append(chan)
    return out


def _parse_end_site(toks: _Tokens, line: int) -> np.ndarray:
    """``End Site { OFFSET x y z }`` (the word End already consumed). Returns [3] float64."""
    tok, sline = toks.next("'Site'")
    if tok.upper() != "SITE":
        raise toks.error(f"expected 'End Site', got 'End {tok}'", sline)
    toks.rest_of_line(sline)
    _open_brace(toks, "End Site")
    offset: np.ndarray | None = None
    while True:
        tok, tline = toks.next("'}' closing End Site")
        if tok == "}":
            break
        if tok.upper() == "OFFSET" and offset is None:
            offset = _parse_offset(toks, tline)
        else:
            raise toks.error(_unexpected(tok, "inside End Site"), tline)
    if offset is None:
        raise toks.error("End Site has no OFFSET", line)
    return offset


# ----------------------------------------------------------------------------- motion


def _parse_motion_header(toks: _Tokens) -> tuple[int, float]:
    """``MOTION Frames: N Frame Time: t``; returns (N, t)."""
    tok, line = toks.next("MOTION")
    if tok.upper() != "MOTION":
        raise toks.error(f"expected MOTION, got '{tok}'", line)
    _expect_label(toks, ["Frames"])
    tok, line = toks.next("the number of frames")
    try:
        num_frames = int(tok)
    except ValueError:
        raise toks.error(f"Frames is not an integer: '{tok}'", line) from None
    if num_frames <= 0:
        raise toks.error(f"no frames (Frames: {num_frames})", line)
    _expect_label(toks, ["Frame", "Time"])
    tok, line = toks.next("the frame time")
    try:
        frame_time = float(tok)
    except ValueError:
        raise toks.error(f"Frame Time is not a number: '{tok}'", line) from None
    if not (np.isfinite(frame_time) and frame_time > 0):
        raise toks.error(f"Frame Time must be positive, got {tok}", line)
    return num_frames, frame_time


def _expect_label(toks: _Tokens, words: list[str]) -> None:
    """Consume a label such as ``Frame Time:``; the colon may be attached or separate."""
    label = " ".join(words) + ":"
    for i, word in enumerate(words):
        tok, line = toks.next(f"'{label}'")
        last = i == len(words) - 1
        if tok.lower() == word.lower() + ":" and last:
            return
        if tok.lower() != word.lower():
            raise toks.error(f"expected '{label}', got '{tok}'", line)
    toks.expect(":")


def _num_channels(joints: list[_Joint]) -> int:
    """Total channel values per frame."""
    return sum(len(j.channels) for j in joints)


def _parse_frames(
    lines: list[str], header_line: int, num_frames: int, num_channels: int, path: str
) -> np.ndarray:
    """Frame values after the MOTION header (which ends on 1-based ``header_line``).

    Blank lines are skipped. Returns [num_frames, num_channels] float64.
    """
    if num_channels == 0:
        raise MocapError("the skeleton has no channels", path, header_line)
    numbered = [(i + 1, s) for i, s in enumerate(lines[header_line:], start=header_line)]
    rows = [(n, s) for n, s in numbered if s.strip()]
    if len(rows) != num_frames:
        _check_frame_count(rows, num_frames, num_channels, len(lines) + 1, path)
    try:
        text = "\n".join(s for _, s in rows)
        data = np.loadtxt(io.StringIO(text), dtype=np.float64, comments=None, ndmin=2)
    except ValueError:
        data = None
    if data is None or data.shape != (num_frames, num_channels) or not np.isfinite(data).all():
        _scan_frames(rows, num_channels, path)
        raise MocapError("cannot parse the frame values", path, rows[0][0])
    return data


def _check_frame_count(
    rows: list[tuple[int, str]], num_frames: int, num_channels: int, eof_line: int, path: str
) -> None:
    """Raise for a frame count that differs from ``Frames:``, locating the problem."""
    got = len(rows)
    if got > num_frames:
        extra_line = rows[num_frames][0]
        raise MocapError(f"expected {num_frames} frames (Frames:), got {got}", path, extra_line)
    _scan_frames(rows[:-1], num_channels, path)
    if rows and len(rows[-1][1].split()) != num_channels:
        line, text = rows[-1]
        raise MocapError(
            f"file ends early: expected {num_frames} frames, got {got - 1} complete ones; "
            f"last line has {len(text.split())} of {num_channels} channel values",
            path,
            line,
        )
    raise MocapError(f"file ends early: expected {num_frames} frames, got {got}", path, eof_line)


def _scan_frames(rows: list[tuple[int, str]], num_channels: int, path: str) -> None:
    """Check frame lines one by one; raise MocapError at the first bad one."""
    for line, text in rows:
        vals = text.split()
        if len(vals) != num_channels:
            raise MocapError(f"expected {num_channels} channel values, got {len(vals)}", path, line)
        for v in vals:
            try:
                if "_" in v:  # float() accepts "1_0"; BVH and numpy's parser do not
                    raise ValueError(v)
                x = float(v)
            except ValueError:
                raise MocapError(f"non-numeric channel value '{v}'", path, line) from None
            if not np.isfinite(x):
                raise MocapError(f"channel value '{v}' is NaN or infinite", path, line)


# ----------------------------------------------------------------------------- units


def _joint_points(joints: list[_Joint], rot: np.ndarray | None = None) -> np.ndarray:
    """Positions of joints and End Sites in file units, root at its OFFSET. [N, 3].

    ``rot`` [J, 4] gives one frame's local rotations (w, x, y, z); None is the rest pose.
    """
    pos = np.zeros((len(joints), 3))
    world = np.zeros((len(joints), 3, 3))
    sites = []
    for i, j in enumerate(joints):
        assert j.offset is not None
        local = np.eye(3) if rot is None else quat_to_matrix(torch.from_numpy(rot[i])).numpy()
        if j.parent < 0:
            pos[i], world[i] = j.offset, local
        else:
            pos[i] = pos[j.parent] + world[j.parent] @ j.offset
            world[i] = world[j.parent] @ local
        if j.end_site is not None:
            sites.append(pos[i] + world[i] @ j.end_site)
    return np.concatenate([pos, np.reshape(sites, (-1, 3))])


def _unit_for_height(h: float) -> str | None:
    """Unit name whose plausible human-height range holds ``h`` (file units), else None."""
    for lo, hi, name in _HEIGHT_RANGES:
        if lo <= h <= hi:
            return name
    return None


UP_AXES = {"y": 1, "z": 2}
MAIN_EXTENT = 0.8  # the up axis's extent must be at least this fraction of the pose's largest


def _detect_units(joints: list[_Joint], first_rot: np.ndarray | None, path: str, units: str | None = None
                  ) -> tuple[str, str]:
    """``(units, up axis)`` from the skeleton's standing height; MocapError if no axis and unit fit.

    In the rest pose (identity rotations), then in the first frame's pose (``first_rot`` [J, 4]):
    the up axis is whichever of Y and Z the skeleton extends further along, provided that extent
    is a main one of the pose (at least ``MAIN_EXTENT`` of the largest over X, Y, Z: LaFAN1's rest
    skeleton lies along X, so its rest pose says nothing and frame 1 decides), and that extent in
    file units is a human height in some unit (in ``units``, when given). Given ``units`` and no
    fit, the file is taken as Y-up.
    """
    rest = _joint_points(joints)
    poses = [("rest pose", rest), ("frame 1", rest if first_rot is None else _joint_points(joints, first_rot))]
    for _, points in poses:
        extent = np.ptp(points, axis=0)
        up = "y" if extent[1] >= extent[2] else "z"
        h = float(extent[UP_AXES[up]])
        if h < MAIN_EXTENT * float(extent.max()):
            continue
        found = _unit_for_height(h)  # the ranges do not overlap: at most one unit fits
        if found is not None and units in (None, found):
            return found, up
    if units is not None:
        return units, "y"
    told = "; ".join(f"{what} X {e[0]:.4g}, Y {e[1]:.4g}, Z {e[2]:.4g}"
                     for what, e in ((what, np.ptp(pts, axis=0)) for what, pts in poses))
    raise MocapError(
        f"cannot find the up axis and length units: the skeleton's extents ({told}; file units) give no "
        f"up axis (Y or Z, the longer, a main extent) whose extent is a human height in any of "
        f"{', '.join(UNIT_SCALES)}; pass units explicitly",
        path,
    )


# ----------------------------------------------------------------------------- rotations


def _joint_rotations(joints: list[_Joint], data: np.ndarray) -> np.ndarray:
    """Local rotations [F, J, 4] from frame values [F, C]; intrinsic, channel order; continuous in
    time, frame 0 with w >= 0."""
    values = torch.from_numpy(data)
    frames, eye = values.shape[0], torch.eye(3, dtype=values.dtype)
    rot = quat_identity((frames, len(joints)), dtype=values.dtype)
    col = 0
    for j, joint in enumerate(joints):
        for kind, axis in joint.channels:
            if kind == "rot":
                step = quat_from_axis_angle(eye[axis].expand(frames, 3), torch.deg2rad(values[:, col]))
                rot[:, j] = quat_mul(rot[:, j], step)
            col += 1
    rot = quat_normalize(rot)
    if frames:
        rot[0] = torch.where(rot[0, :, :1] < 0, -rot[0], rot[0])
    return quat_unroll(rot, 0).numpy()


def _root_positions(root: _Joint, data: np.ndarray) -> np.ndarray:
    """Root translation [F, 3] in file units: position channels replace the OFFSET axes."""
    assert root.offset is not None
    pos = np.tile(root.offset, (data.shape[0], 1))
    for col, (kind, axis) in enumerate(root.channels):
        if kind == "pos":
            pos[:, axis] = data[:, col]
    return pos


def _build(
    path: str,
    joints: list[_Joint],
    data: np.ndarray,
    rot: np.ndarray,
    frame_time: float,
    units: str,
    up: str = "y",
) -> BvhMotion:
    """Assemble the BvhMotion from frame values [F, C] and rotations [F, J, 4] (lengths to m)."""
    scale = UNIT_SCALES[units]
    offsets = np.array([j.offset for j in joints], dtype=np.float64) * scale
    sites = {i: j.end_site * scale for i, j in enumerate(joints) if j.end_site is not None}
    return BvhMotion(
        path=path,
        names=[j.name for j in joints],
        parents=[j.parent for j in joints],
        offsets_m=offsets,
        end_sites_m=sites,
        root_pos_m=_root_positions(joints[0], data) * scale,
        rot_l=rot,
        fps=1.0 / frame_time,
        units=units,
        scale=scale,
        up=up,
    )


# ----------------------------------------------------------------------------- writing
def write_bvh(clip, path: str | os.PathLike) -> Path:
    """Write ``clip`` (a :class:`~supertrack.mocap.skeleton.Clip`: Z up, metres) as a BVH file in
    centimetres with Z up, which :func:`read_bvh` (and ``load_bvh``) read back as the same motion:
    the root with position and ``Zrotation Yrotation Xrotation`` channels, every other joint with
    those three rotations (``R = Rz @ Ry @ Rx``), an End Site on every leaf (the skeleton's end site,
    or a point at the joint). Joints are written depth first (so their order may differ from the
    skeleton's)."""
    skel = clip.skeleton
    children: dict[int, list[int]] = {j: [] for j in range(skel.num_joints)}
    for j, p in enumerate(skel.parents):
        if p >= 0:
            children[p].append(j)
    offsets = skel.offsets.double().numpy() * 100.0
    lines, order = ["HIERARCHY"], []

    def fmt(v) -> str:
        return " ".join(f"{float(x):.6f}" for x in v)

    def write_joint(j: int, depth: int) -> None:
        pad = "  " * depth
        root = skel.parents[j] < 0
        lines.extend([f"{pad}{'ROOT' if root else 'JOINT'} {skel.names[j]}", f"{pad}{{",
                      f"{pad}  OFFSET {fmt(np.zeros(3) if root else offsets[j])}",
                      f"{pad}  CHANNELS " + ("6 Xposition Yposition Zposition " if root else "3 ")
                      + "Zrotation Yrotation Xrotation"])
        order.append(j)
        for c in children[j]:
            write_joint(c, depth + 1)
        if not children[j]:
            end = skel.end_sites.get(j)
            site = np.zeros(3) if end is None else end.double().numpy() * 100.0
            lines.extend([f"{pad}  End Site", f"{pad}  {{", f"{pad}    OFFSET {fmt(site)}", f"{pad}  }}"])
        lines.append(f"{pad}}}")

    write_joint(skel.parents.index(-1), 0)
    m = quat_to_matrix(clip.rot_l.double()[:, order]).numpy()  # [F, J, 3, 3]
    # R = Rz(a) Ry(b) Rx(c): R[2, 0] = -sin b, R[1, 0] / R[0, 0] = tan a, R[2, 1] / R[2, 2] = tan c.
    b = np.arcsin(np.clip(-m[..., 2, 0], -1.0, 1.0))
    a = np.arctan2(m[..., 1, 0], m[..., 0, 0])
    c = np.arctan2(m[..., 2, 1], m[..., 2, 2])
    euler = np.degrees(np.stack((a, b, c), axis=-1)).reshape(len(m), -1)  # [F, 3J]
    values = np.concatenate((clip.root_pos.double().numpy() * 100.0, euler), axis=1)
    lines += ["MOTION", f"Frames: {len(values)}", f"Frame Time: {1.0 / clip.fps:.8f}"]
    lines += [" ".join(f"{v:.5f}" for v in row) for row in values]
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")
    return path
