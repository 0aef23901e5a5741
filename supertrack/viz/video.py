"""Videos of a run: the policy tracking a clip, and the world model's open-loop prediction (Fig. 1)."""

from __future__ import annotations

import contextlib
import math
from pathlib import Path

import numpy as np
import torch

from supertrack.errors import SupertrackError
from supertrack.eval.run import Run
from supertrack.sim.shard import GymShard
from supertrack.viz.ghost import check_place, default_place, placed
from supertrack.viz.live import single_shard
from supertrack.viz.render import GHOST_RGBA, PREDICTION_RGBA, Scene, write_video

VIDEO_FPS = 30.0


def _shard(run: Run, clip: str | None, seed: int = 0, start_s: float = 0.0) -> tuple[GymShard, int]:
    """One character in the reference pose of ``clip`` (default: the first) at second ``start_s`` of it."""
    ref = run.reference
    shard = single_shard(run, seed)
    if clip is None:
        c = 0
    elif clip in ref.names:
        c = ref.names.index(clip)
    else:
        raise SupertrackError(f"unknown clip {clip!r}; known: {ref.names}")
    shard.place(torch.tensor([0]), torch.tensor([c]), torch.tensor([start_frame(run, c, start_s)]))
    return shard, c


def start_frame(run: Run, c: int, start_s: float) -> int:
    """The frame of clip ``c`` at second ``start_s``; a clear error where the clip has no such second (the
    last frame has no next one to track, so it is not a start)."""
    ref = run.reference
    last_s = (int(ref.clip_len[c]) - 2) / ref.fps
    if not 0.0 <= start_s <= last_s:
        raise SupertrackError(f"--start {start_s:g}: clip {ref.names[c]!r} starts from 0 to {last_s:.2f} s")
    return int(round(start_s * ref.fps))


def _act(run: Run, shard: GymShard, policy=None):
    """One deterministic control step; returns the PD targets used."""
    with torch.no_grad():
        targets = shard.control(policy or run.models.policy)
    shard.advance()
    return targets.rot, targets.vel


def _qpos(shard: GymShard) -> np.ndarray:
    return shard.qpos(0)


@contextlib.contextmanager
def _rendering(scene: Scene, frames: list, progress):
    """Around a rendering loop that fills ``frames``: Ctrl-C stops it and keeps what was rendered, the
    scene is closed either way, and nothing rendered is an error."""
    try:
        yield
    except KeyboardInterrupt:
        if progress is not None:
            progress(f"  interrupted: writing the {len(frames)} frames rendered so far")
    finally:
        scene.close()
    if not frames:
        raise SupertrackError("nothing was rendered")


def write_strip(images: list[np.ndarray], out: str | Path) -> Path:
    """Images ``[H, W, 3]`` side by side, as one PNG."""
    from PIL import Image

    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.concatenate(images, axis=1)).save(out)
    return out


def strip_steps(at: list[float] | None, seconds: float, fps: float) -> list[int]:
    """The control steps (0-based) after which a strip's frames are taken: at the times ``at`` (seconds;
    default four, evenly to ``seconds``), each the step whose end is nearest, so a frame at 1.02 s is
    labelled 1.02 s."""
    times = list(at) if at else [seconds * (k + 1) / 4 for k in range(4)]
    if not times or min(times) <= 0:
        raise SupertrackError(f"a strip's moments must be after 0 s (got {times})")
    return [max(0, int(round(t * fps)) - 1) for t in times]


def render_tracking(run: Run, out: str | Path, seconds: float = 10.0, clip: str | None = None,
                    width: int = 640, height: int = 480, progress=None, at: list[float] | None = None,
                    ghost: str | None = None, start_s: float = 0.0) -> Path:
    """The simulated character following ``clip`` (default: the first) from its second ``start_s`` (in
    the clip's own seconds, e.g. a stretch where `eval` says episodes end) with the reference as a
    translucent ghost, drawn at ``ghost`` (``character`` or ``world``, :mod:`supertrack.viz.ghost`;
    default: :func:`~supertrack.viz.ghost.default_place`). A non-cyclic clip that
    ends restarts from its first frame. ``.png`` gives a strip of the moments ``at`` (seconds, left to
    right in the order given; default four, evenly to ``seconds``); ``.mp4``/``.gif`` a video."""
    gym = run.config.gym
    ghost = check_place(ghost or default_place(gym))
    shard, c = _shard(run, clip, start_s=start_s)
    name = run.reference.names[c]
    fps = run.reference.fps
    strip = Path(out).suffix.lower() == ".png"
    if strip:
        picks = strip_steps(at, seconds, fps)
        steps, want = max(picks) + 1, set(picks)
    else:
        every = max(1, int(round(fps / VIDEO_FPS)))
        steps, want = int(seconds * fps), set(range(0, int(seconds * fps), every))
    scene = Scene(run.character, 1, width, height, [GHOST_RGBA], terrain=gym.terrain, boxes=gym.boxes)
    frames = []
    with _rendering(scene, frames, progress):
        _track(run, shard, scene, c, name, steps, want, frames, progress, ghost)
    if strip:  # the frames come in time order; the strip's in the order the moments were asked
        by_step = dict(zip(sorted(want), frames, strict=False))
        return write_strip([by_step[p] for p in picks if p in by_step], out)
    return write_video(frames, out, fps / every)


def _track(run: Run, shard: GymShard, scene: Scene, c: int, name: str, steps: int, want: set[int],
           frames: list, progress, ghost: str) -> None:
    """``steps`` control steps of the policy, a frame drawn after each step in ``want``, the ghost at ``ghost``."""
    fps = run.reference.fps
    where = "on the character" if ghost == "character" else "in the world"
    for i in range(steps):
        _act(run, shard)
        if i in want:
            scene.set_puppet(0, placed(shard.kinematic(0).kin[0], shard.sim[0], ghost))
            clip_s = int(run.reference.clip_frame(shard.clip[:1], shard.t[:1])) / fps  # within a cyclic loop
            frames.append(scene.frame(_qpos(shard), f"{name}   t = {(i + 1) / fps:5.2f} s, clip {clip_s:.2f} s   "
                                      f"(ghost: mocap, {where})", t=(i + 1) / fps))
        ref = run.reference
        if not bool(ref.cyclic[c]) and int(shard.t[0]) >= int(ref.clip_len[c]) - 1:
            shard.place(torch.tensor([0]), torch.tensor([c]), torch.tensor([0]))
            scene.cut()
        if progress is not None and (i + 1) % int(5 * fps) == 0:
            progress(f"  {(i + 1) / fps:.0f} s rendered")


def render_steered(live, out: str | Path, seconds: float, player, width: int = 640, height: int = 480,
                   progress=None) -> Path:
    """A :class:`~supertrack.control.live.SteeredCharacter` (``live``) whose controller ``player``
    drives (what asks for ``(velocity [2], facing)`` each frame: the scripted RandomPlayer), the
    controller's pose as the ghost, drawn at ``live.ghost_place``; after a fall it starts again in the
    controller's pose."""
    run = live.run
    gym = run.config.gym
    scene = Scene(run.character, 1, width, height, [GHOST_RGBA], terrain=gym.terrain, boxes=gym.boxes)
    every = max(1, int(round(live.fps / VIDEO_FPS)))
    frames = []
    where = "on the character" if live.ghost_place == "character" else "in the world"
    with _rendering(scene, frames, progress):
        for i in range(int(seconds * live.fps)):
            vel, facing = player()
            live.ask(vel, facing)
            live.step()
            if i % every == 0:
                scene.set_puppet(0, live.ghost_bodies())
                label = (f"steered: {float(vel.norm()):.1f} m/s towards {math.degrees(float(facing)):4.0f} deg   "
                         f"t = {(i + 1) / live.fps:5.2f} s   falls {live.falls}   (ghost: the controller, {where})")
                frames.append(scene.frame(_qpos(live.shard), label, t=(i + 1) / live.fps))
            if progress is not None and (i + 1) % int(5 * live.fps) == 0:
                progress(f"  {(i + 1) / live.fps:.0f} s rendered, {live.falls} falls")
    return write_video(frames, out, live.fps / every)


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
                                  follow=p.pos[0].numpy(), t=k * dt))
    scene.close()
    if Path(out).suffix.lower() == ".png":
        return write_strip([images[i] for i in np.linspace(0, frames_ahead, 4).round().astype(int)], out)
    return write_video(images, out, fps=10.0)
