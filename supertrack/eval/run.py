"""Open a run folder: its config, character, reference and trained networks."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from supertrack.character.character import Character
from supertrack.character.reference import Reference, build_reference
from supertrack.character.registry import get_character
from supertrack.errors import SupertrackError
from supertrack.learn import checkpoint
from supertrack.learn.config import TrainConfig, load_yaml
from supertrack.learn.trainer import Models, build_models, empty_stats
from supertrack.mocap.database import load_database


@dataclass
class Run:
    """A trained run, ready to evaluate."""

    path: Path
    config: TrainConfig
    character: Character
    reference: Reference
    models: Models
    iteration: int
    samples: int


def open_run(path: str | Path, data: str | list[str] | None = None) -> Run:
    """Load ``path`` (a run folder). ``data`` replaces the run's own data spec for the reference."""
    path = Path(path)
    if not (path / "config.yaml").exists() or not (path / checkpoint.CHECKPOINT).exists():
        raise SupertrackError(f"{path} is not a run folder (needs config.yaml and {checkpoint.CHECKPOINT})")
    cfg = load_yaml(path / "config.yaml")
    train_db = load_database(cfg.data)
    character = get_character(cfg.character, train_db)
    if data is not None:
        db = load_database(data)
        if db.skeleton.names != train_db.skeleton.names:
            raise SupertrackError(f"--data {data}: its skeleton differs from the one {path} was trained on")
    else:
        db = train_db
    reference = build_reference(db.clips, character, db.weights)
    state = checkpoint.load(path / checkpoint.CHECKPOINT)
    models = build_models(cfg, character, empty_stats(character))
    models.world_model.load_state_dict(state["world_model"])
    models.policy.load_state_dict(state["policy"])
    models.world_model.eval()
    models.policy.eval()
    return Run(path, cfg, character, reference, models, int(state["iteration"]), int(state["samples"]))
