"""Which character a database gets: ``get_character(name, database)``."""

from __future__ import annotations

from collections.abc import Callable

from supertrack.character.character import Character
from supertrack.character.from_deepmimic import build_deepmimic
from supertrack.character.from_skeleton import build_from_skeleton
from supertrack.errors import SupertrackError
from supertrack.mocap import deepmimic
from supertrack.mocap.database import Database


def _deepmimic(db: Database) -> Character:
    if db.character_file is None:
        raise SupertrackError("the DeepMimic humanoid needs DeepMimic data (e.g. --data deepmimic:walk)")
    return build_deepmimic(deepmimic.read_character(db.character_file), db.skeleton)


def _from_skeleton(db: Database) -> Character:
    name = db.clips[0].name if len(db.clips) == 1 else f"{db.clips[0].name}+{len(db.clips) - 1}"
    return build_from_skeleton(db.skeleton, f"skeleton:{name}", db.clips)


CHARACTERS: dict[str, Callable[[Database], Character]] = {
    "deepmimic_humanoid": _deepmimic,
    "from_skeleton": _from_skeleton,
}


def get_character(name: str, db: Database) -> Character:
    """Build character ``name`` for ``db``; ``'auto'`` picks the DeepMimic humanoid for DeepMimic
    data and a character built from the skeleton otherwise."""
    if name == "auto":
        name = "deepmimic_humanoid" if db.kind == "deepmimic" else "from_skeleton"
    if name not in CHARACTERS:
        raise SupertrackError(f"unknown character {name!r}; known: {['auto', *CHARACTERS]}")
    return CHARACTERS[name](db)


def describe(character: Character, skeleton_names: list[str]) -> dict:
    """What the builder made of a skeleton: bodies and joints kept, joints dropped, hinges, total
    mass and shapes (counted from the character's MJCF)."""
    import mujoco

    model = mujoco.MjModel.from_xml_string(character.mjcf)
    shapes: dict[str, int] = {}
    for g in range(model.ngeom):
        if model.geom_bodyid[g] > 0:
            kind = mujoco.mjtGeom(model.geom_type[g]).name.removeprefix("mjGEOM_").lower()
            shapes[kind] = shapes.get(kind, 0) + 1
    kept = set(character.body_names)
    return {"character": character.name, "skeleton_joints": len(skeleton_names), "bodies": character.num_bodies,
            "joints": character.num_joints, "hinges": int(character.hinge_mask.sum()),
            "mass_kg": round(float(model.body_mass.sum()), 2), "shapes": shapes,
            "dropped": [n for n in skeleton_names if n not in kept]}
