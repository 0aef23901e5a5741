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
