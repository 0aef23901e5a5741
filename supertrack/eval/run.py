"""Open a run folder: its config, character, reference and trained networks."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

import yaml

from supertrack.baseline import config as ppo_config
from supertrack.baseline.config import PPOConfig
from supertrack.character.character import Character
from supertrack.character.reference import Reference, build_reference
from supertrack.character.registry import get_character
from supertrack.errors import SupertrackError
from supertrack.learn import checkpoint
from supertrack.learn.config import TrainConfig, from_dict
from supertrack.learn.trainer import Models, build_models, empty_stats
from supertrack.mocap.database import Database, load_database
from supertrack.mocap.skeleton import reorder_joints
from supertrack.sim.step import GymConfig, with_world
from supertrack.sim.terrain import Ground


@dataclass
class Run:
    """A trained run, ready to evaluate: SuperTrack's (``algorithm`` "supertrack") or the PPO
    baseline's ("ppo", which has no world model)."""

    path: Path
    config: TrainConfig | PPOConfig
    character: Character
    reference: Reference
    models: Models
    iteration: int
    samples: int
    algorithm: str = "supertrack"
    data_note: str | None = None  # set when the reference is of data the run was not trained on
    tags: list[set[str]] | None = None  # each clip's tags (the database's), in the reference's order

    def set_world(self, gym: GymConfig) -> None:
        """Run from now on with the gym settings ``gym`` (another ground, boxes): they become
        ``config.gym``, and networks that see the ground (trained on rough ground, §4.2) see its terrain
        (flat: height 0 everywhere); networks trained on flat ground see none either way."""
        self.config.gym = gym
        for net in (self.models.policy, self.models.world_model):
            if net is not None and getattr(net, "ground", None) is not None:
                net.ground = Ground.seen(gym.terrain)

    def world_model(self):
        """The trained world model; a clear error for a PPO run."""
        if self.models.world_model is None:
            raise SupertrackError(f"{self.path} is a {self.algorithm} run: it has no world model")
        return self.models.world_model


def open_run(path: str | Path, data: str | list[str] | None = None, weights: str | Path | None = None,
             world: dict[str, dict] | None = None, average: bool = True) -> Run:
    """Load ``path`` (a run folder). ``data`` replaces the run's own data spec for the reference;
    ``weights`` names another checkpoint of the run (a file in ``snapshots/``, or a path) to load
    instead of its last one. Where the run kept an average of its policy's weights
    (``policy.ema``), that average is the policy, unless ``average`` is False (the trained weights
    themselves, what the same run without the average would have). ``world`` changes the ground and
    boxes it is run with (``{"terrain": {"amplitude": 0.1}, "boxes": {"mass": 5}}``; :meth:`Run.set_world`)."""
    path = Path(path)
    if not (path / "config.yaml").exists() or not (path / checkpoint.CHECKPOINT).exists():
        raise SupertrackError(f"{path} is not a run folder (needs config.yaml and {checkpoint.CHECKPOINT})")
    ckpt = path / checkpoint.CHECKPOINT if weights is None else checkpoint_file(path, str(weights))
    raw = yaml.safe_load((path / "config.yaml").read_text())
    cfg = ppo_config.from_dict(raw) if ppo_config.is_ppo(raw) else from_dict(raw)
    train_db = load_database(cfg.data)
    character = get_character(cfg.character, train_db)
    db, note = train_db, None
    specs = [data] if isinstance(data, str) else data
    if specs is not None and list(specs) != list(cfg.data):
        db = _in_order_of(train_db, load_database(specs))
        note = _other_data_note(path, cfg.data, specs, train_db, db)
    reference = build_reference(db.clips, character, db.weights)
    state = checkpoint.load(ckpt)
    if isinstance(cfg, PPOConfig):
        from supertrack.baseline.ppo import build_policy  # rsl_rl, only for a PPO run

        models = Models(None, build_policy(cfg, character, empty_stats(character).state))
        algorithm = "ppo"
    else:
        models = build_models(cfg, character, empty_stats(character))
        models.world_model.load_state_dict(state["world_model"])
        models.world_model.eval()
        algorithm = "supertrack"
    models.policy.load_state_dict(state["policy_ema"] if average and "policy_ema" in state else state["policy"])
    models.policy.eval()
    run = Run(path, cfg, character, reference, models, int(state["iteration"]), int(state["samples"]), algorithm,
              note, db.tags)
    if world:
        run.set_world(with_world(cfg.gym, **world))
    return run


def checkpoint_file(path: Path, weights: str) -> Path:
    """The checkpoint ``--checkpoint`` names: ``best`` (the run's ``best.pt``), a file in the run's
    ``snapshots/``, or a path."""
    if weights == "best":
        ckpt = path / checkpoint.BEST
        if not ckpt.exists():
            raise SupertrackError(f"--checkpoint best: {path} kept no {checkpoint.BEST} (a SuperTrack run keeps one "
                                  "at its checkpoints once its training curve has 64 episodes; a PPO run none)")
        return ckpt
    ckpt = Path(weights) if Path(weights).exists() else path / "snapshots" / weights
    if not ckpt.exists():
        kept = sorted(p.name for p in (path / "snapshots").glob("*.pt"))
        raise SupertrackError(f"--checkpoint {weights}: no such file (snapshots of {path}: {kept or 'none'}"
                              + (", or best" if (path / checkpoint.BEST).exists() else "") + ")")
    return ckpt


def _in_order_of(train_db: Database, db: Database) -> Database:
    """``db`` with its clips' joints in the training data's order, where they are the same joints in
    another order (a BVH written from DeepMimic data, given with DeepMimic's own files); else ``db``."""
    names = train_db.skeleton.names
    if db.skeleton.names == names:
        return db
    try:
        clips = [reorder_joints(c, names) for c in db.clips]
    except ValueError:
        return db  # other joints, or not a tree in that order: _other_data_note says the skeletons differ
    return dataclasses.replace(db, clips=clips)


def _other_data_note(path: Path, trained: list[str], specs: list[str], train_db, db) -> str:
    """What to say when evaluating on data the run was not trained on; SupertrackError if its skeleton
    is another (joint names or tree)."""
    a, b = train_db.skeleton, db.skeleton
    if a.names != b.names or a.parents != b.parents:
        raise SupertrackError(f"--data {', '.join(specs)}: its skeleton ({b.num_joints} joints) is not the one {path} "
                              f"was trained on ({a.num_joints} joints, from {', '.join(trained)})")
    gap_cm = 100.0 * float((a.offsets - b.offsets).norm(dim=-1).max())
    return (f"{', '.join(specs)} is not the data {path} was trained on ({', '.join(trained)}); same skeleton "
            f"({a.num_joints} joints), bone offsets within {gap_cm:.1f} cm of the training data's")
