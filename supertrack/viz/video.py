"""Videos of a run: the policy tracking a clip, and the world model's open-loop prediction (Fig. 1)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from supertrack.errors import SupertrackError
from supertrack.eval.run import Run
from supertrack.sim.shard import GymShard
from supertrack.viz.live import single_shard
from supertrack.viz.render import GHOST_RGBA, PREDICTION_RGBA, Scene, write_video

VIDEO_FPS = 30.0


def _shard(run: Run, clip: str | None, seed: int = 0) -> tuple[GymShard, int]:
    ref = run.reference
    shard = single_shard(run, seed)
    if clip is None:
        c = 0
    elif clip in ref.names:
        c = ref.names.index(clip)
    else:
        raise SupertrackError(f"unknown clip {clip!r}; known: {ref.names}")
    shard.place(torch.tensor([0]), torch.tensor([c]), torch.tensor([0]))
    return shard, c


def _act(run: Run, shard: GymShard, policy=None):
    """One deterministic control step; returns the PD targets used."""
    with torch.no_grad():
        targets = shard.control(policy or run.models.policy)
    shard.advance()
    return targets.rot, targets.vel


def _qpos(shard: GymShard) -> np.ndarray:
    return shard.qpos(0)


def render_tracking(run: Run, out: str | Path, seconds: float = 10.0, clip: str | None = None,
                    width: int = 640, height: int = 480, progress=None) -> Path:
    """The simulated character following ``clip`` (default: the first) with the reference as a
    translucent ghost. A non-cyclic clip that ends restarts from its first frame."""
    shard, c = _shard(run, clip)
    name = run.reference.names[c]
    gym = run.config.gym
    scene = Scene(run.character, 1, width, height, [GHOST_RGBA], terrain=gym.terrain, boxes=gym.boxes)
    fps = run.reference.fps
    every = max(1, int(round(fps / VIDEO_FPS)))
    frames = []
    steps = int(seconds * fps)
    try:
        _track(run, shard, scene, c, name, steps, every, frames, progress)
    except KeyboardInterrupt:  # keep what was rendered
        if progress is not None:
            progress(f"  interrupted: writing the {len(frames)} frames rendered so far")
    scene.close()
    if not frames:
        raise SupertrackError("nothing was rendered")
    return write_video(frames, out, fps / every)


def _track(run: Run, shard: GymShard, scene: Scene, c: int, name: str, steps: int, every: int,
           frames: list, progress) -> None:
    fps = run.reference.fps
    for i in range(steps):
        _act(run, shard)
        if i % every == 0:
            scene.set_puppet(0, shard.kinematic(0).kin[0])
            frames.append(scene.frame(_qpos(shard), f"{name}   t = {(i + 1) / fps:5.2f} s   (ghost: mocap)"))
        ref = run.reference
        if not bool(ref.cyclic[c]) and int(shard.t[0]) >= int(ref.clip_len[c]) - 1:
            shard.place(torch.tensor([0]), torch.tensor([c]), torch.tensor([0]))
        if progress is not None and (i + 1) % int(5 * fps) == 0:
            progress(f"  {(i + 1) / fps:.0f} s rendered")


def render_world_model(run: Run, out: str | Path, frames_ahead: int = 32, warmup_s: float = 1.0,
                       width: int = 640, height: int = 480) -> Path:
    """Fig. 1: from the same start, the real simulation (solid) and the world model's open-loop
    prediction with the same PD targets (orange), for ``frames_ahead`` frames. ``.png`` gives a
    strip of four moments; ``.mp4``/``.gif`` a slowed-down video."""
    world_model = run.world_model()
    shard, c = _shard(run, None, seed=1)
    for _ in range(int(warmup_s * run.reference.fps)):
        _act(run, shard)
    x = shard.sim
    dt = 1.0 / run.reference.fps
    sims, preds = [_qpos(shard)], [x[0]]
    with torch.no_grad():
        for _ in range(frames_ahead):
            t_rot, t_vel = _act(run, shard)
            x = world_model.step(x, t_rot, t_vel, dt)
            sims.append(_qpos(shard))
            preds.append(x[0])
    gym = run.config.gym
    scene = Scene(run.character, 1, width, height, [PREDICTION_RGBA], terrain=gym.terrain, boxes=gym.boxes)
    images = []
    for k, (q, p) in enumerate(zip(sims, preds, strict=True)):
        scene.set_puppet(0, p)
        images.append(scene.frame(q, f"frame {k:2d}/{frames_ahead}   solid: simulation   orange: world model",
                                  follow=p.pos[0].numpy()))
    scene.close()
    out = Path(out)
    if out.suffix.lower() == ".png":
        from PIL import Image

        picks = [images[i] for i in np.linspace(0, frames_ahead, 4).round().astype(int)]
        out.parent.mkdir(parents=True, exist_ok=True)
        Image.fromarray(np.concatenate(picks, axis=1)).save(out)
        return out
    return write_video(images, out, fps=10.0)
