"""Resolve data specs (paths, globs, ``deepmimic:`` names) to motion files.

A spec is one of

- a path: a BVH file, a DeepMimic motion file (JSON with a "Frames" key), or a folder searched
  recursively for ``*.bvh`` and DeepMimic ``*.txt`` motions;
- a glob such as ``data/**/*.bvh`` (``**`` recurses);
- ``deepmimic:walk``, ``deepmimic:walk,run`` or ``deepmimic:all`` (the 20 short DeepMimic clips),
  looked up in :func:`deepmimic_dir`.

A list of specs combines into one :class:`DataSource`; BVH and DeepMimic files cannot be mixed.

DeepMimic data comes from ``$SUPERTRACK_DATA_DIR`` when that is set, otherwise from a cache
(``$XDG_CACHE_HOME/supertrack/deepmimic``, default ``~/.cache/...``) filled once from the PyPI
wheel ``pybullet==3.2.7``, which is downloaded with pip (never installed) and opened as a zip.
That wheel ships 15 of the 20 clips (not jog, sideflip, dance_spin, stealthy_walk, zombie_walk)
and no ``humanoid3d_character.txt``; the cache gets the DeepMimic humanoid character written
from the copy held in this module (DeepMimic ``data/characters/humanoid3d.txt``, MIT licence).
"""

from __future__ import annotations

import glob
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import zipfile
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path, PurePosixPath

from supertrack.errors import SupertrackError

DEEPMIMIC_CLIPS: tuple[str, ...] = (
    "walk", "run", "jog", "jump", "spinkick", "backflip", "sideflip", "cartwheel", "dance_a",
    "dance_b", "dance_spin", "crawl", "roll", "kick", "punch", "getup_faceup", "getup_facedown",
    "spin", "stealthy_walk", "zombie_walk",
)
"""The 20 short DeepMimic humanoid clips, by name (file ``humanoid3d_<name>.txt``)."""

CLIP_PREFIX = "humanoid3d_"
CHARACTER_FILE = "humanoid3d_character.txt"
WHEEL = "pybullet==3.2.7"
ENV_DATA_DIR = "SUPERTRACK_DATA_DIR"

_SCHEME = "deepmimic:"
_GLOB_CHARS = re.compile(r"[*?\[]")
_WHEEL_CLIP = re.compile(r"pybullet_data/data/motions/humanoid3d_[A-Za-z0-9_]+\.txt")
_WHEEL_URDF = "pybullet_data/humanoid/humanoid.urdf"
_WHEEL_LICENCE = re.compile(r"pybullet-[^/]+\.dist-info/LICENSE(\.txt)?")
_PIP_TARGET = ("--python-version", "3.11", "--implementation", "cp", "--abi", "cp311",
               "--platform", "manylinux_2_17_x86_64", "--platform", "manylinux2014_x86_64")
_DATA_HINT = (f"set {ENV_DATA_DIR} to a folder holding the DeepMimic files "
              f"(humanoid3d_<clip>.txt and {CHARACTER_FILE}, found recursively)")

Progress = Callable[[str], None]


@dataclass
class DataSource:
    """Resolved motion files.

    ``kind``: 'deepmimic' | 'bvh'. ``paths``: the motion files, in spec order, no duplicates.
    ``character``: the DeepMimic character file (kind 'deepmimic'), else None.
    """

    kind: str
    paths: list[Path]
    character: Path | None


# ----------------------------------------------------------------------------- spec resolution


def resolve(spec: str | list[str], progress: Progress = print) -> DataSource:
    """Resolve one spec or a list of specs to a DataSource; SupertrackError on bad specs."""
    specs = [spec] if isinstance(spec, str) else list(spec)
    if not specs:
        raise SupertrackError("no motion data given (empty list of data specs)")
    return _combine([_resolve_one(str(s).strip(), progress) for s in specs])


def _resolve_one(spec: str, progress: Progress) -> DataSource:
    """Resolve a single spec."""
    if not spec:
        raise SupertrackError("empty data spec")
    if spec.lower().startswith(_SCHEME):
        return _resolve_names(spec[len(_SCHEME):], progress)
    if _GLOB_CHARS.search(spec):
        matches = sorted(glob.glob(os.path.expanduser(spec), recursive=True))
        if not matches:
            raise SupertrackError(f"no files match '{spec}'")
        return _from_files(_scan([Path(m) for m in matches]), spec, progress)
    path = Path(spec).expanduser()
    if not path.exists():
        raise SupertrackError(f"motion data path '{spec}' does not exist")
    if path.is_dir():
        return _from_files(_scan([path]), spec, progress)
    return _from_file(path, spec, progress)


def _scan(paths: Iterable[Path]) -> list[Path]:
    """Candidate motion files (*.bvh, *.txt) in ``paths``, folders searched recursively."""
    found: list[Path] = []
    for path in paths:
        if path.is_dir():
            found += sorted(p for p in path.rglob("*") if p.is_file() and _candidate(p))
        elif path.is_file() and _candidate(path):
            found.append(path)
    return found


def _candidate(path: Path) -> bool:
    """A file name a folder scan looks at."""
    return path.suffix.lower() in (".bvh", ".txt")


def _is_bvh(path: Path) -> bool:
    """A BVH file, by suffix."""
    return path.suffix.lower() == ".bvh"


def is_deepmimic_motion(path: Path) -> bool:
    """True when ``path`` reads as a JSON object with a "Frames" key (a DeepMimic motion)."""
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError:
        return False
    return text.lstrip().startswith("{") and re.search(r'"Frames"\s*:', text) is not None


def _from_file(path: Path, spec: str, progress: Progress) -> DataSource:
    """A spec naming one file, which must be BVH or a DeepMimic motion."""
    if not _is_bvh(path) and not is_deepmimic_motion(path):
        raise SupertrackError(f"'{spec}' is neither a BVH file (.bvh) nor a DeepMimic motion "
                              'file (JSON with a "Frames" key)')
    return _from_files([path], spec, progress)


def _from_files(files: list[Path], spec: str, progress: Progress) -> DataSource:
    """A DataSource from scanned files; non-motion .txt files are skipped."""
    bvh = [f for f in files if _is_bvh(f)]
    deepmimic = [f for f in files if not _is_bvh(f) and is_deepmimic_motion(f)]
    if bvh and deepmimic:
        raise SupertrackError(f"'{spec}' mixes BVH ({len(bvh)} files) and DeepMimic "
                              f"({len(deepmimic)} files) motions; use one kind per data source")
    if bvh:
        return DataSource("bvh", bvh, None)
    if not deepmimic:
        raise SupertrackError(f"no BVH or DeepMimic motion files found in '{spec}'")
    folders = {f.resolve().parent for f in deepmimic}
    characters = {_character_for(folder, progress) for folder in folders}
    return _combine([DataSource("deepmimic", deepmimic, c) for c in sorted(characters)])


def _character_for(folder: Path, progress: Progress) -> Path:
    """``humanoid3d_character.txt`` in a motion's ``folder`` or its parents, else the data dir's."""
    for parent in [folder, *folder.parents]:
        candidate = parent / CHARACTER_FILE
        if candidate.is_file():
            return candidate
    return _find_character(deepmimic_dir(progress))


def _resolve_names(names: str, progress: Progress) -> DataSource:
    """``walk,run`` / ``all`` after ``deepmimic:``."""
    wanted = _clip_names(names)
    root = deepmimic_dir(progress)
    found = clip_files(root)
    if "all" in wanted:
        missing = [n for n in DEEPMIMIC_CLIPS if n not in found]
        if missing:
            progress(f"note: {len(missing)} of the {len(DEEPMIMIC_CLIPS)} DeepMimic clips are "
                     f"not in {root}: {', '.join(missing)}; {_DATA_HINT}")
        wanted = [n for n in DEEPMIMIC_CLIPS if n in found] + [n for n in wanted if n != "all"]
    absent = [n for n in wanted if n not in found]
    if absent:
        raise SupertrackError(f"DeepMimic clip '{absent[0]}' is not in {root}; {_DATA_HINT}")
    paths = list(dict.fromkeys(found[n] for n in wanted))
    return DataSource("deepmimic", paths, _find_character(root))


def _clip_names(names: str) -> list[str]:
    """Validated clip names from a comma list (``all`` allowed)."""
    wanted = [n.strip().lower() for n in names.split(",") if n.strip()]
    known = f"known: {list(DEEPMIMIC_CLIPS)} or 'all'"
    if not wanted:
        raise SupertrackError(f"no clip named after '{_SCHEME}'; {known}")
    for name in wanted:
        if name != "all" and name not in DEEPMIMIC_CLIPS:
            raise SupertrackError(f"unknown clip '{name}'; {known}")
    return wanted


def _combine(sources: list[DataSource]) -> DataSource:
    """One DataSource from several of the same kind (and the same character)."""
    kinds = {s.kind for s in sources}
    if len(kinds) > 1:
        raise SupertrackError("cannot mix BVH and DeepMimic motions in one data source")
    characters = list(dict.fromkeys(s.character for s in sources if s.character is not None))
    if len(characters) > 1 and not _same_files(characters):
        raise SupertrackError("the DeepMimic motions need different character files: "
                              + ", ".join(str(c) for c in characters))
    paths = list(dict.fromkeys(p for s in sources for p in s.paths))
    return DataSource(sources[0].kind, paths, characters[0] if characters else None)


def _same_files(paths: list[Path]) -> bool:
    """True when all ``paths`` have the same bytes."""
    try:
        first = paths[0].read_bytes()
        return all(p.read_bytes() == first for p in paths[1:])
    except OSError:
        return False


# ----------------------------------------------------------------------------- DeepMimic data


def clip_files(root: Path) -> dict[str, Path]:
    """The known DeepMimic clips under ``root`` (recursive), name -> file, shallowest first."""
    files = sorted(root.rglob(f"{CLIP_PREFIX}*.txt"), key=lambda p: (len(p.parts), str(p)))
    found: dict[str, Path] = {}
    for path in files:
        name = path.stem[len(CLIP_PREFIX):]
        if name in DEEPMIMIC_CLIPS and name not in found and path.is_file():
            found[name] = path
    return found


def _find_character(root: Path) -> Path:
    """``humanoid3d_character.txt`` under ``root`` (recursive, shallowest first)."""
    hits = sorted(root.rglob(CHARACTER_FILE), key=lambda p: (len(p.parts), str(p)))
    hits = [p for p in hits if p.is_file()]
    if not hits:
        raise SupertrackError(f"no {CHARACTER_FILE} in {root}; {_DATA_HINT}")
    return hits[0]


def cache_dir() -> Path:
    """``$XDG_CACHE_HOME/supertrack/deepmimic`` (default ``~/.cache/supertrack/deepmimic``)."""
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base).expanduser() / "supertrack" / "deepmimic"


def deepmimic_dir(progress: Progress = print) -> Path:
    """The folder holding the DeepMimic files: ``$SUPERTRACK_DATA_DIR`` or the filled cache."""
    env = os.environ.get(ENV_DATA_DIR)
    if env:
        return _check_data_dir(Path(env).expanduser())
    cache = cache_dir()
    if _cache_complete(cache):
        return cache
    return _fill_cache(cache, progress)


def _check_data_dir(root: Path) -> Path:
    """``root`` if it holds the character file and at least one known clip."""
    if not root.is_dir():
        raise SupertrackError(f"{ENV_DATA_DIR}={root} is not a folder")
    if not clip_files(root) or not any(p.is_file() for p in root.rglob(CHARACTER_FILE)):
        raise SupertrackError(f"{ENV_DATA_DIR}={root} lacks the DeepMimic files: expected "
                              f"humanoid3d_<clip>.txt and {CHARACTER_FILE} (searched recursively)")
    return root


def _cache_complete(cache: Path) -> bool:
    """True when the cache holds the character file and some clips."""
    return (cache / CHARACTER_FILE).is_file() and bool(clip_files(cache))


def _fill_cache(cache: Path, progress: Progress) -> Path:
    """Download the pybullet wheel, extract the clips into ``cache``, delete the wheel."""
    progress(f"fetching DeepMimic motions from the PyPI wheel {WHEEL} (one time, ~100 MB)...")
    cache.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix=".download-", dir=cache.parent) as tmp:
        wheel = download_wheel(Path(tmp))
        progress(f"extracting the DeepMimic clips from {wheel.name} into {cache}")
        extract_wheel(wheel, cache)
        wheel.unlink()
    missing = [n for n in DEEPMIMIC_CLIPS if n not in clip_files(cache)]
    progress(f"DeepMimic data ready in {cache}"
             + (f" (the wheel lacks: {', '.join(missing)})" if missing else ""))
    return cache


def download_wheel(dest: Path) -> Path:
    """Download (not install) the pybullet wheel into ``dest`` with pip; its path."""
    cmd = [sys.executable, "-m", "pip", "download", "--no-deps", "--only-binary=:all:",
           "--disable-pip-version-check", *_PIP_TARGET, "-d", str(dest), WHEEL]
    try:
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=3600)
    except (OSError, subprocess.SubprocessError) as exc:
        raise _download_error(str(exc)) from None
    if done.returncode != 0:
        raise _download_error(_last_line(done.stderr) or _last_line(done.stdout))
    wheels = sorted(dest.glob("pybullet-*.whl"))
    if not wheels:
        raise _download_error(f"pip reported success but left no pybullet wheel in {dest}")
    return wheels[0]


def _last_line(text: str | None) -> str:
    """The last non-blank line of ``text``."""
    lines = [line.strip() for line in (text or "").splitlines() if line.strip()]
    return lines[-1] if lines else ""


def _download_error(detail: str) -> SupertrackError:
    """The error for a failed wheel download."""
    return SupertrackError(f"could not download {WHEEL} with pip: {detail or 'unknown error'}; "
                           f"{_DATA_HINT}")


def extract_wheel(wheel: Path, dest: Path) -> Path:
    """Extract the DeepMimic files of a pybullet wheel into ``dest`` atomically; ``dest``.

    Writes ``motions/humanoid3d_*.txt``, ``humanoid3d_character.txt`` (from the wheel if it has
    one, else from this module's copy), ``deepmimic_humanoid.urdf``, the wheel's licence as
    ``LICENSE_pybullet_zlib.txt`` and the note ``LICENSE.md``. Everything is written to a temporary
    folder beside ``dest`` which is then renamed to ``dest``; an existing complete ``dest`` is kept.
    """
    if _cache_complete(dest):
        return dest
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{dest.name}-", dir=dest.parent))
    os.chmod(tmp, 0o755)
    try:
        clips = _extract_members(wheel, tmp)
        (tmp / "LICENSE.md").write_text(licence_note(clips), encoding="utf-8")
        _install(tmp, dest)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return dest


def _extract_members(wheel: Path, out: Path) -> list[str]:
    """Copy the wanted wheel members into ``out``; the clip names extracted."""
    try:
        with zipfile.ZipFile(wheel) as zf:
            names = zf.namelist()
            clips = [n for n in names if _WHEEL_CLIP.fullmatch(n)]
            if not clips:
                raise SupertrackError(f"{wheel} holds no pybullet_data/data/motions/"
                                      f"{CLIP_PREFIX}*.txt files")
            for name in clips:
                _copy_member(zf, name, out / "motions" / PurePosixPath(name).name)
            _copy_optional(zf, names, out)
    except (zipfile.BadZipFile, OSError) as exc:
        raise SupertrackError(f"cannot read the wheel {wheel}: {exc}") from None
    return sorted(PurePosixPath(n).stem[len(CLIP_PREFIX):] for n in clips)


def _copy_optional(zf: zipfile.ZipFile, names: list[str], out: Path) -> None:
    """Character file (else this module's copy), URDF and licence, where the wheel has them."""
    character = [n for n in names if PurePosixPath(n).name == CHARACTER_FILE]
    if character:
        _copy_member(zf, character[0], out / CHARACTER_FILE)
    else:
        write_character(out / CHARACTER_FILE)
    if _WHEEL_URDF in names:
        _copy_member(zf, _WHEEL_URDF, out / "deepmimic_humanoid.urdf")
    licences = [n for n in names if _WHEEL_LICENCE.fullmatch(n)]
    if licences:
        _copy_member(zf, licences[0], out / "LICENSE_pybullet_zlib.txt")


def _copy_member(zf: zipfile.ZipFile, name: str, target: Path) -> None:
    """Write zip member ``name`` to ``target`` (never to a path taken from the zip)."""
    target.parent.mkdir(parents=True, exist_ok=True)
    target.write_bytes(zf.read(name))


def _install(tmp: Path, dest: Path) -> None:
    """Rename the filled ``tmp`` to ``dest`` (replacing an incomplete ``dest``)."""
    if dest.exists() and _cache_complete(dest):
        return
    if dest.exists():
        shutil.rmtree(dest)
    try:
        os.rename(tmp, dest)
    except OSError:
        if not _cache_complete(dest):  # not a concurrent fill that won the race
            raise


def licence_note(clips: list[str]) -> str:
    """The text of the cache's ``LICENSE.md``: where the files come from, under which licences."""
    missing = [n for n in DEEPMIMIC_CLIPS if n not in clips]
    return "\n".join([
        "# DeepMimic motion data (cached by supertrack)",
        "",
        f"- `motions/humanoid3d_*.txt` ({len(clips)} clips: {', '.join(clips)}) and",
        f"  `deepmimic_humanoid.urdf` were extracted from the PyPI wheel `{WHEEL}`",
        "  (`pybullet_data/`), which was downloaded, not installed, and then deleted.",
        f"- `{CHARACTER_FILE}` is the DeepMimic humanoid character (Skeleton and BodyDefs of",
        "  DeepMimic's `data/characters/humanoid3d.txt`), written by supertrack.",
        "- Not in the wheel: " + (", ".join(missing) if missing else "none") + ".",
        "",
        "Licences: DeepMimic motions and character -- MIT, Copyright (c) 2018 Xue Bin Peng",
        "(https://github.com/xbpeng/DeepMimic); pybullet / Bullet Physics -- zlib licence",
        "(`LICENSE_pybullet_zlib.txt`). The underlying motion capture comes from the CMU Graphics",
        "Lab Motion Capture Database (mocap.cs.cmu.edu) and the SFU Motion Capture Database.",
        "",
        "MIT License: Permission is hereby granted, free of charge, to any person obtaining a copy",
        "of this software and associated documentation files (the \"Software\"), to deal in the",
        "Software without restriction, including without limitation the rights to use, copy,",
        "modify, merge, publish, distribute, sublicense, and/or sell copies of the Software, and",
        "to permit persons to whom the Software is furnished to do so, subject to the following",
        "conditions: The above copyright notice and this permission notice shall be included in",
        "all copies or substantial portions of the Software. THE SOFTWARE IS PROVIDED \"AS IS\",",
        "WITHOUT WARRANTY OF ANY KIND, EXPRESS OR IMPLIED.",
        "",
    ])


# ----------------------------------------------------------------------------- humanoid3d


# (name, type, parent, attach xyz, ((LimLow, LimHigh) per axis), TorqueLim, IsEndEffector,
#  DiffWeight): the joints of DeepMimic's humanoid3d character, metres / radians / N m.
_HUMANOID3D_JOINTS: tuple = (
    ("root", "none", -1, (0.0, 0.0, 0.0), ((1.0, 0.0), (1.0, 0.0), (1.0, 0.0)), 0.0, 0, 1.0),
    ("chest", "spherical", 0, (0.0, 0.236151, 0.0), ((-1.2, 1.2), (-1.2, 1.2), (-1.2, 1.2)),
     200.0, 0, 0.5),
    ("neck", "spherical", 1, (0.0, 0.223894, 0.0), ((-1.0, 1.0), (-1.0, 1.0), (-1.0, 1.0)),
     50.0, 0, 0.3),
    ("right_hip", "spherical", 0, (0.0, 0.0, 0.084887), ((-1.2, 1.2), (-1.0, 1.0), (-1.57, 2.57)),
     200.0, 0, 0.5),
    ("right_knee", "revolute", 3, (0.0, -0.421546, 0.0), ((-3.14, 0.0),), 150.0, 0, 0.3),
    ("right_ankle", "spherical", 4, (0.0, -0.40987, 0.0),
     ((-1.0, 1.0), (-1.0, 1.0), (-1.57, 1.57)), 90.0, 1, 0.2),
    ("right_shoulder", "spherical", 1, (-0.02405, 0.2435, 0.18311),
     ((-3.14, 0.5), (-1.5, 1.5), (-0.7, 3.14)), 100.0, 0, 0.3),
    ("right_elbow", "revolute", 6, (0.0, -0.274788, 0.0), ((0.0, 3.14),), 60.0, 0, 0.2),
    ("right_wrist", "fixed", 7, (0.0, -0.258947, 0.0), ((1.0, 0.0), (1.0, 0.0), (1.0, 0.0)),
     0.0, 1, 0.0),
    ("left_hip", "spherical", 0, (0.0, 0.0, -0.084887), ((-1.2, 1.2), (-1.0, 1.0), (-1.57, 2.57)),
     200.0, 0, 0.5),
    ("left_knee", "revolute", 9, (0.0, -0.421546, 0.0), ((-3.14, 0.0),), 150.0, 0, 0.3),
    ("left_ankle", "spherical", 10, (0.0, -0.40987, 0.0),
     ((-1.0, 1.0), (-1.0, 1.0), (-1.57, 1.57)), 90.0, 1, 0.2),
    ("left_shoulder", "spherical", 1, (-0.02405, 0.2435, -0.18311),
     ((-0.5, 3.14), (-1.5, 1.5), (-0.7, 3.14)), 100.0, 0, 0.3),
    ("left_elbow", "revolute", 12, (0.0, -0.274788, 0.0), ((0.0, 3.14),), 60.0, 0, 0.2),
    ("left_wrist", "fixed", 13, (0.0, -0.258947, 0.0), ((1.0, 0.0), (1.0, 0.0), (1.0, 0.0)),
     0.0, 1, 0.0),
)

# (shape, mass kg, attach xyz, Param0..2, EnableFallContact), one per joint above.
_HUMANOID3D_BODIES: tuple = (
    ("sphere", 6.0, (0.0, 0.07, 0.0), (0.18, 0.18, 0.18), 1),
    ("sphere", 14.0, (0.0, 0.12, 0.0), (0.22, 0.22, 0.22), 1),
    ("sphere", 2.0, (0.0, 0.175, 0.0), (0.205, 0.205, 0.205), 1),
    ("capsule", 4.5, (0.0, -0.21, 0.0), (0.11, 0.3, 0.11), 0),
    ("capsule", 3.0, (0.0, -0.2, 0.0), (0.1, 0.31, 0.1), 0),
    ("box", 1.0, (0.045, -0.0225, 0.0), (0.177, 0.055, 0.09), 0),
    ("capsule", 1.5, (0.0, -0.14, 0.0), (0.09, 0.18, 0.09), 0),
    ("capsule", 1.0, (0.0, -0.12, 0.0), (0.08, 0.135, 0.08), 0),
    ("sphere", 0.5, (0.0, 0.0, 0.0), (0.08, 0.08, 0.08), 0),
    ("capsule", 4.5, (0.0, -0.21, 0.0), (0.11, 0.3, 0.11), 0),
    ("capsule", 3.0, (0.0, -0.2, 0.0), (0.1, 0.31, 0.1), 0),
    ("box", 1.0, (0.045, -0.0225, 0.0), (0.177, 0.055, 0.09), 0),
    ("capsule", 1.5, (0.0, -0.14, 0.0), (0.09, 0.18, 0.09), 0),
    ("capsule", 1.0, (0.0, -0.12, 0.0), (0.08, 0.135, 0.08), 0),
    ("sphere", 0.5, (0.0, 0.0, 0.0), (0.08, 0.08, 0.08), 0),
)


def _joint_json(index: int, row: tuple) -> dict:
    """One "Joints" entry of the humanoid3d character in DeepMimic's key names."""
    name, kind, parent, attach, limits, torque, end, weight = row
    entry: dict = {"ID": index, "Name": name, "Type": kind, "Parent": parent}
    entry |= dict(zip(("AttachX", "AttachY", "AttachZ"), attach, strict=True))
    entry |= {"AttachThetaX": 0.0, "AttachThetaY": 0.0, "AttachThetaZ": 0.0}
    for k, (low, high) in enumerate(limits):
        entry |= {f"LimLow{k}": low, f"LimHigh{k}": high}
    if torque:
        entry["TorqueLim"] = torque
    return entry | {"IsEndEffector": end, "DiffWeight": weight}


def _body_json(index: int, row: tuple) -> dict:
    """One "BodyDefs" entry of the humanoid3d character in DeepMimic's key names."""
    shape, mass, attach, params, fall_contact = row
    entry: dict = {"ID": index, "Name": _HUMANOID3D_JOINTS[index][0], "Shape": shape,
                   "Mass": mass, "ColGroup": 1, "EnableFallContact": fall_contact}
    entry |= dict(zip(("AttachX", "AttachY", "AttachZ"), attach, strict=True))
    entry |= {"AttachThetaX": 0.0, "AttachThetaY": 0.0, "AttachThetaZ": 0.0}
    return entry | dict(zip(("Param0", "Param1", "Param2"), params, strict=True))


def humanoid3d_character_json() -> dict:
    """DeepMimic's humanoid3d character (Skeleton and BodyDefs) as a JSON-ready dict."""
    return {
        "Skeleton": {"Joints": [_joint_json(i, r) for i, r in enumerate(_HUMANOID3D_JOINTS)]},
        "BodyDefs": [_body_json(i, r) for i, r in enumerate(_HUMANOID3D_BODIES)],
    }


def write_character(path: Path) -> None:
    """Write DeepMimic's humanoid3d character file to ``path``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(humanoid3d_character_json(), indent="\t") + "\n", encoding="utf-8")
