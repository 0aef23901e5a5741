"""Load motion files into clips in the project's frame, and hold them as a database.

Every clip comes out Z-up, in metres, resampled to 60 Hz; cyclic clips are made seamless.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from supertrack.errors import SupertrackError
from supertrack.mocap import bvh, deepmimic
from supertrack.mocap.mirror import TAG as MIRROR_TAG
from supertrack.mocap.mirror import mirror_clip
from supertrack.mocap.skeleton import Clip, Skeleton, make_seamless, resample, resample_at, y_up_to_z_up
from supertrack.mocap.sources import DataSource, Progress, combine, resolve_each
from supertrack.mocap.spec import split_weighted

FPS = 60.0
_DOFS = {"none": "free", "spherical": "ball", "revolute": "hinge", "fixed": "fixed"}


@dataclass
class Database:
    """Clips on one skeleton, with per-clip sampling weights and tags.

    Fields: ``clips``; ``weights [C]`` (default: each clip's duration, i.e. uniform over frames);
    ``tags``: a set of words per clip (see :func:`clip_tags`); ``kind``: 'deepmimic' | 'bvh';
    ``character_file``: the DeepMimic character file, if any.
    """

    clips: list[Clip]
    weights: list[float]
    tags: list[set[str]] = field(default_factory=list)
    kind: str = "bvh"
    character_file: Path | None = None

    @property
    def skeleton(self) -> Skeleton:
        return self.clips[0].skeleton

    @property
    def num_frames(self) -> int:
        return sum(c.num_frames for c in self.clips)

    def select(self, tag: str) -> Database:
        """The clips carrying ``tag``; ``SupertrackError`` if none does."""
        keep = [i for i, t in enumerate(self.tags) if tag in t]
        if not keep:
            known = sorted(set().union(*self.tags))
            raise SupertrackError(f"no clip has tag {tag!r}; known tags: {known}")
        return Database([self.clips[i] for i in keep], [self.weights[i] for i in keep],
                        [self.tags[i] for i in keep], self.kind, self.character_file)


def skeleton_from_deepmimic(character: deepmimic.DeepMimicCharacter) -> Skeleton:
    """The DeepMimic character's joint tree (Y-up, as in the file)."""
    for j in character.joints:
        if np.abs(j.attach_theta).max() > 1e-9:
            raise SupertrackError(f"{character.path}: joint {j.name!r} has a rotated frame (AttachTheta), "
                                  "which is not supported")
    axes = torch.tensor(np.tile(deepmimic.REVOLUTE_AXIS, (len(character.joints), 1)), dtype=torch.float64)
    return Skeleton(
        names=[j.name for j in character.joints],
        parents=[j.parent for j in character.joints],
        offsets=torch.tensor(np.stack([j.attach for j in character.joints]), dtype=torch.float64),
        dofs=[_DOFS[j.type] for j in character.joints],
        hinge_axes=axes,
    )


def load_deepmimic(path: Path, character: deepmimic.DeepMimicCharacter, skel_y: Skeleton) -> Clip:
    """A DeepMimic motion as a 60 Hz Z-up clip (its per-frame ``dt`` may vary)."""
    m = deepmimic.read_motion(path, character)
    skel, root, rot = y_up_to_z_up(skel_y, torch.tensor(m.root_pos), torch.tensor(m.rot_l))
    times = np.concatenate([[0.0], np.cumsum(m.dt[:-1])])  # [F] time of each frame
    if len(times) > 1 and np.any(np.diff(times) <= 0):
        raise SupertrackError(f"{path}: frame times must increase (dt > 0 before the last frame)")
    src_fps = (len(times) - 1) / times[-1] if times[-1] > 0 else FPS
    clip = Clip(m.name, skel, root, rot, fps=src_fps, cyclic=m.cyclic, source=str(path),
                source_fps=float(round(src_fps, 3)), units="m")
    if len(times) > 1:
        # Fractional source frame index of each 60 Hz sample, through the (maybe uneven) times.
        t60 = np.arange(0.0, times[-1] + 1e-9, 1.0 / FPS)
        pos = np.interp(t60, times, np.arange(len(times), dtype=np.float64))
        clip = resample_at(clip, torch.tensor(pos), FPS)
    return make_seamless(clip)


def load_bvh(path: Path, units: str | None = None) -> Clip:
    """A BVH take as a 60 Hz Z-up clip (a Y-up file turned, a Z-up one as it is). All non-root joints
    are 3-DoF."""
    m = bvh.read_bvh(path, units)
    n = len(m.names)
    skel_y = Skeleton(
        names=list(m.names), parents=list(m.parents),
        offsets=torch.tensor(m.offsets_m, dtype=torch.float64),
        dofs=["free"] + ["ball"] * (n - 1),
        hinge_axes=torch.tensor([[1.0, 0.0, 0.0]] * n, dtype=torch.float64),
        end_sites={j: torch.tensor(v, dtype=torch.float64) for j, v in m.end_sites_m.items()},
    )
    skel_y.offsets[0] = 0.0  # the root's translation is in root_pos
    root, rot = torch.tensor(m.root_pos_m), torch.tensor(m.rot_l)
    skel = skel_y
    if m.up == "y":
        skel, root, rot = y_up_to_z_up(skel_y, root, rot)
    clip = Clip(Path(path).stem, skel, root, rot, fps=m.fps, source=str(path), source_fps=m.fps,
                units=m.units, up=m.up)
    return resample(clip, FPS)


def _same_skeleton(a: Skeleton, b: Skeleton) -> bool:
    return a.names == b.names and a.parents == b.parents and torch.allclose(a.offsets, b.offsets, atol=1e-3)


def _check_one_skeleton(clips: list[Clip]) -> None:
    """SupertrackError naming the files of each skeleton when ``clips`` are on more than one."""
    groups: list[list[Clip]] = []
    for c in clips:
        group = next((g for g in groups if _same_skeleton(g[0].skeleton, c.skeleton)), None)
        if group is None:
            groups.append([c])
        else:
            group.append(c)
    if len(groups) > 1:
        def files(g: list[Clip]) -> str:
            names = [Path(c.source).name for c in g]
            return ", ".join(names[:6]) + (f" and {len(names) - 6} more" if len(names) > 6 else "")

        raise SupertrackError(f"the takes are on {len(groups)} different skeletons, and one database holds one: "
                              + "; ".join(f"skeleton {i + 1} ({g[0].skeleton.num_joints} joints): {files(g)}"
                                          for i, g in enumerate(groups)))


def clip_tags(clip: Clip, kind: str) -> set[str]:
    """The words a clip answers to in ``#exclude=``: its kind, its file's folder, its name, and each
    ``_``-separated word of its name with and without trailing digits (``ground2_subject2`` ->
    ``ground2``, ``ground``, ``subject2``, ``subject``)."""
    stem = Path(clip.source).stem if clip.source else clip.name
    words = [w for w in stem.split("_") if w]
    tags = {kind, clip.name, stem, *words, *(w.rstrip("0123456789") for w in words)}
    if clip.source:
        tags.add(Path(clip.source).parent.name)
    return {t for t in tags if t}


def cut_clip(clip: Clip, start_s: float, end_s: float | None) -> Clip:
    """Seconds ``start_s`` to ``end_s`` (None or past the end: the end) of ``clip``, a one-shot clip
    named ``name[A-Bs]`` after the span kept; SupertrackError if that holds fewer than two frames."""
    first = int(round(start_s * clip.fps))
    last = clip.num_frames - 1 if end_s is None else min(int(round(end_s * clip.fps)), clip.num_frames - 1)
    if last - first < 1:
        raise SupertrackError(f"{clip.source or clip.name}: seconds {start_s:g}-{'' if end_s is None else f'{end_s:g}'}"
                              f" hold fewer than two frames (the clip lasts {clip.duration:.2f} s)")
    return _frames(clip, first, last)


def _frames(clip: Clip, first: int, last: int) -> Clip:
    """Frames ``first`` to ``last`` (both kept) of ``clip``, one-shot, named ``name[A-Bs]`` after them."""
    label = f"{round(first / clip.fps, 2):g}-{round(last / clip.fps, 2):g}s"  # to the hundredth
    return dataclasses.replace(clip, name=f"{clip.name}[{label}]", root_pos=clip.root_pos[first:last + 1],
                               rot_l=clip.rot_l[first:last + 1], cyclic=False)


UPRIGHT_MARGIN_S = 0.5  # dropped at each end of a stretch that borders a low part: the way down and up
UPRIGHT_MIN_S = 2.0  # shorter stretches are dropped


def upright_stretches(clip: Clip, root_above_m: float, margin_s: float = UPRIGHT_MARGIN_S,
                      min_s: float = UPRIGHT_MIN_S) -> list[Clip]:
    """The stretches of ``clip`` in which its root stays at least ``root_above_m`` above the ground
    (z = 0), each ``margin_s`` shorter at an end that borders a lower frame, those of ``min_s`` or more,
    in order, each cut as :func:`cut_clip` names it; ``[clip]`` itself if no frame is lower."""
    low = clip.root_pos[:, 2] < root_above_m  # [F]
    if not bool(low.any()):
        return [clip]
    m = int(round(margin_s * clip.fps))
    near = torch.nn.functional.max_pool1d(low.float()[None, None], 2 * m + 1, stride=1, padding=m)[0, 0] > 0  # [F]
    keep = (~near).int()
    edges = torch.diff(torch.cat([keep.new_zeros(1), keep, keep.new_zeros(1)]))
    starts, ends = torch.nonzero(edges == 1).flatten(), torch.nonzero(edges == -1).flatten()  # [first, end)
    need = int(round(min_s * clip.fps))
    return [_frames(clip, int(a), int(b) - 1) for a, b in zip(starts, ends, strict=True) if b - a >= need]


def load_database(spec: str | list[str], units: str | None = None, progress: Progress = print) -> Database:
    """Resolve a data spec (see :func:`supertrack.mocap.sources.resolve`, and
    :mod:`supertrack.mocap.spec` for ``#exclude=``, ``#seconds=``, ``#root-above=``, ``#mirror`` and the
    weights) and load every clip. A clip's sampling weight is its duration times its spec's weight."""
    specs = [spec] if isinstance(spec, str) else list(spec)
    parsed = [item for s in specs for item in split_weighted(str(s))]
    parts = resolve_each([base for base, _ in parsed], progress)
    source: DataSource = combine(parts)  # one kind, one character
    named = [part.paths for part in parts]
    loaded: dict[Path, Clip] = {}
    if source.kind == "deepmimic":
        character = deepmimic.read_character(source.character)
        skel_y = skeleton_from_deepmimic(character)
        loaded = {p: load_deepmimic(p, character, skel_y) for p in source.paths}
    else:
        loaded = {p: load_bvh(p, units) for p in source.paths}
        _check_one_skeleton(list(loaded.values()))
    clips, tags, weights, seen, excluded = [], [], [], set(), []
    for (_, opts), paths in zip(parsed, named, strict=True):
        for path in paths:
            clip = loaded[path]
            words = clip_tags(clip, source.kind) | opts.tags
            if {w.lower() for w in words} & opts.exclude:
                excluded.append(clip.name)
                continue
            if opts.cut:
                clip = cut_clip(clip, opts.start_s, opts.end_s)
            pieces = [clip]
            if opts.root_above_m is not None:
                pieces = upright_stretches(clip, opts.root_above_m)
                if not (len(pieces) == 1 and pieces[0] is clip):
                    progress(_stretches_line(clip, pieces, opts.root_above_m))
                if not pieces:
                    excluded.append(clip.name)
            for piece in pieces:
                piece_words = words
                if opts.mirror:
                    piece, piece_words = mirror_clip(piece), words | {MIRROR_TAG}
                if (path, piece.name) in seen:
                    continue
                seen.add((path, piece.name))
                clips.append(piece)
                tags.append(piece_words)
                weights.append(max(piece.duration, 1.0 / FPS) * opts.weight)
    if not clips and any(opts.root_above_m is not None for _, opts in parsed):
        raise SupertrackError(f"#root-above= leaves no stretch of {UPRIGHT_MIN_S:g} s or more of {', '.join(specs)} "
                              f"(left out: {', '.join(excluded)})")
    if not clips:
        known = sorted(set().union(*(clip_tags(c, source.kind) for c in loaded.values())))
        raise SupertrackError(f"#exclude= leaves no clip of {', '.join(specs)} (left out: {', '.join(excluded)}); "
                              f"the clips' tags: {known}")
    return Database(clips, weights, tags, source.kind, source.character)


def _stretches_line(clip: Clip, pieces: list[Clip], root_above_m: float) -> str:
    """What loading says of a clip that ``#root-above=`` cut into ``pieces``."""
    kept = sum(p.duration for p in pieces)
    return (f"{clip.name}: {len(pieces)} stretch{'es' if len(pieces) != 1 else ''} with the root above "
            f"{root_above_m:g} m kept, {kept:.1f} of {clip.duration:.1f} s")


def clip_summary(clip: Clip) -> dict:
    """What ``supertrack data inspect`` prints for one clip."""
    return {
        "clip": clip.name,
        "source": clip.source,
        "frames_60hz": clip.num_frames,
        "source_fps": round(clip.source_fps, 3),
        "duration_s": round(clip.duration, 3),
        "joints": clip.skeleton.num_joints,
        "units": clip.units,
        "up": clip.up,
        "cyclic": clip.cyclic,
        "height_m": round(float(_standing_height(clip)), 3),
    }


def _standing_height(clip: Clip) -> float:
    from supertrack.mocap.skeleton import forward_kinematics

    pos, _ = forward_kinematics(clip.skeleton, clip.root_pos[:1].double(), clip.rot_l[:1].double())
    z = pos[0, :, 2]
    return float(z.max() - z.min()) if math.isfinite(float(z.max())) else float("nan")
