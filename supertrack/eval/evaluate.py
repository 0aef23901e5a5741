"""The paper's figures for a policy (METHOD.md §5), computed the same way every time.

Every character runs one evaluation episode, deterministically (no noise), from a random
reference start. A fall (head height off the reference by more than 0.25 m, after 48 frames) ends
it; there is no 512-frame cap. When a non-cyclic clip ends without a fall the character is put at a
new random reference frame and the episode's clock runs on; cyclic clips loop.

- ``survival``: S(t), the fraction of episodes alive at t = 5, 10, 30, 60 s (those within
  ``max_seconds``), with the whole curve for plotting.
- ``normalized_episode_length``: mean of ``min(frames survived, 512) / 512``, the training
  curve's measure on 512-frame episodes.
- ``pos_err_w_m``, ``pos_err_l_m``: mean distance between simulated and kinematic bodies, world and
  root-local, over every frame before a fall; ``rot_err_rad``: mean joint rotation error.
- ``falls``: where in the motion each episode that ended did so, and why,
  ``{"clip", "t_s", "why", "off_m", "off_deg"}``
  (the clip, the second of it the character was tracking, and one of ``END_CAUSES``: it fell, its
  root strayed from the reference's place (``gym.drift_m``) or turned from its heading
  (``gym.drift_rad``; the two drift ends count on rough ground and with ``drift_on_flat``), or the
  simulation diverged), and how far its root then was from the reference's place (m) and heading
  (degrees; on flat ground, where the drift ends none, a fall's tells whether it came after the
  character had wandered), in clip order: :func:`fall_moments` groups them into the moments of the
  data that fell the most episodes (what ``#seconds=`` could cut, say); ``ends``, how many ended by
  each cause.
Each figure comes with a 95% interval over episodes (normal approximation).

:func:`evaluate_per_clip` runs the same evaluation on each clip alone and averages the figures over
clips by their sampling weights (their durations, unless the data says otherwise).
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass

import torch

from supertrack.character.character import Character
from supertrack.character.reference import Reference, joint_targets
from supertrack.learn.features import local
from supertrack.math.quat import quat_angle
from supertrack.sim.shard import GymShard
from supertrack.sim.step import END_CAUSES, GymConfig, Policy, failure_cause, for_watching, root_offset
from supertrack.state import BodyState

SURVIVAL_TIMES_S = (5, 10, 30, 60)
EPISODE_FRAMES = 512


@dataclass
class EvalConfig:
    episodes: int = 64  # evaluation episodes (characters simulated together)
    max_seconds: float = 60.0  # length of the survival measurement
    seed: int = 0


def _interval(x: torch.Tensor) -> float:
    """Half-width of a 95% normal interval of the mean of ``x [N]``."""
    return float(1.96 * x.float().std() / math.sqrt(x.numel())) if x.numel() > 1 else float("nan")


def evaluate(character: Character, reference: Reference, policy: Policy, gym_cfg: GymConfig,
             cfg: EvalConfig, progress=None, perturb=None) -> dict:
    """Run the evaluation episodes; returns the JSON-ready figures (see the module docstring).
    ``perturb(frame, shard)``, if given, is called before each control step (a push, say)."""
    n = cfg.episodes
    shard = GymShard(character, reference, for_watching(gym_cfg), n, seed=cfg.seed)
    fps = reference.fps
    frames = int(round(cfg.max_seconds * fps))
    alive = torch.ones(n, dtype=torch.bool)
    age = torch.zeros(n, dtype=torch.long)  # frames survived
    err_w, err_l, err_r, err_frames = (torch.zeros(n, dtype=torch.float64) for _ in range(4))
    curve = []
    # (clip, frame, cause, root offset) chunks of the episodes that ended: where in its clip, why, how far off
    end_chunks = []
    head = character.head
    with torch.no_grad():
        for f in range(frames):
            if perturb is not None:
                perturb(f, shard)
            kin_next = shard.kin_next
            shard.control(policy)
            sim = shard.advance()
            age += alive.long()
            cause = failure_cause(sim, kin_next, head, age, gym_cfg)
            ended = cause > 0  # by any of END_CAUSES
            ok = alive & ~ended
            down = alive & ended
            if down.any():
                end_chunks.append((shard.clip[down].clone(), shard.t[down].clone(), cause[down].clone(),
                                   torch.stack(root_offset(sim, kin_next), dim=-1)[down]))
            _accumulate(character, sim, kin_next, ok, err_w, err_l, err_r, err_frames)
            alive &= ~ended
            curve.append(float(alive.float().mean()))
            _restart_finished_clips(shard, reference)
            if progress is not None and (f + 1) % int(10 * fps) == 0:
                progress(f"  {(f + 1) / fps:5.0f} s: {int(alive.sum())}/{n} alive")
            if not alive.any():
                curve += [0.0] * (frames - f - 1)
                break
    lengths = age.clamp(max=EPISODE_FRAMES).float() / EPISODE_FRAMES
    has = err_frames > 0
    per_w = err_w[has] / err_frames[has]
    per_l = err_l[has] / err_frames[has]
    per_r = err_r[has] / err_frames[has]
    total = err_frames.sum().clamp_min(1)
    survival = {f"{t}s": curve[int(t * fps) - 1] for t in SURVIVAL_TIMES_S if int(t * fps) <= len(curve)}
    falls = where_fell(reference, *(torch.cat(c) for c in zip(*end_chunks, strict=True))) if end_chunks else []
    return {
        "episodes": n,
        "seed": cfg.seed,
        "max_seconds": cfg.max_seconds,
        "survival": survival,
        "normalized_episode_length": round(float(lengths.mean()), 4),
        "normalized_episode_length_ci95": round(_interval(lengths), 4),
        "pos_err_w_m": round(float(err_w.sum() / total), 4),
        "pos_err_w_m_ci95": round(_interval(per_w), 4),
        "pos_err_l_m": round(float(err_l.sum() / total), 4),
        "pos_err_l_m_ci95": round(_interval(per_l), 4),
        "rot_err_rad": round(float(err_r.sum() / total), 4),
        "rot_err_rad_ci95": round(_interval(per_r), 4),
        "mean_survival_s": round(float(age.float().mean()) / fps, 2),
        "survival_curve": [round(c, 4) for c in curve[:: max(1, int(fps) // 10)]],
        "survival_curve_dt_s": max(1, int(fps) // 10) / fps,
        "falls": falls,
        "ends": ends_by_cause(falls),
    }


def where_fell(reference: Reference, clip: torch.Tensor, frame: torch.Tensor, cause: torch.Tensor,
               off: torch.Tensor) -> list[dict]:
    """``{"clip": name, "t_s": second of the clip, "why": cause, "off_m", "off_deg"}`` for each ended
    episode: ``clip``, ``frame``, ``cause [k]`` (a cause is :func:`~supertrack.sim.step.failure_cause`'s
    code) and ``off [k, 2]`` (:func:`~supertrack.sim.step.root_offset`'s metres and radians as the episode
    ended), a cyclic clip's frame taken within its loop (``Reference.clip_frame``); sorted by clip order,
    then time."""
    rows = sorted(zip(clip.tolist(), reference.clip_frame(clip, frame).tolist(), cause.tolist(),
                      off[:, 0].tolist(), torch.rad2deg(off[:, 1]).tolist(), strict=True))
    return [{"clip": reference.names[c], "t_s": round(f / reference.fps, 2), "why": END_CAUSES[w - 1],
             "off_m": _finite(m, 3), "off_deg": _finite(d, 0)} for c, f, w, m, d in rows]


def _finite(x: float, digits: int) -> float | None:
    """``x`` rounded, or None where it is not finite (a diverged episode's offset)."""
    return round(x, digits) if math.isfinite(x) else None


def ends_by_cause(falls: list[dict]) -> dict[str, int]:
    """How many of ``falls`` (:func:`where_fell`'s) ended by each of ``END_CAUSES``, every cause named."""
    counts = Counter(f["why"] for f in falls)
    return {why: counts[why] for why in END_CAUSES}


def fall_moments(falls: list[dict], bin_s: float = 5.0) -> list[dict]:
    """``falls`` (:func:`where_fell`'s) counted in ``bin_s``-second stretches of each clip: one row
    ``{"clip", "from_s", "to_s", "falls"}`` per stretch with a fall, the most falls first (then by
    clip and time, in the order the clips first appear in ``falls``)."""
    if bin_s <= 0:
        raise ValueError(f"bin_s={bin_s!r}: seconds, more than 0")
    order = {name: i for i, name in enumerate(dict.fromkeys(f["clip"] for f in falls))}
    counts = Counter((f["clip"], math.floor(f["t_s"] / bin_s)) for f in falls)
    rows = sorted(counts.items(), key=lambda kv: (-kv[1], order[kv[0][0]], kv[0][1]))
    return [{"clip": c, "from_s": round(b * bin_s, 2), "to_s": round((b + 1) * bin_s, 2), "falls": n}
            for (c, b), n in rows]


def falls_line(falls: list[dict], episodes: int, top: int = 4, bin_s: float = 5.0, named: bool = True) -> str:
    """Where most of ``episodes`` ended, on one line: the ``top`` stretches of :func:`fall_moments`, each
    named by its clip unless ``named`` is False (the evaluation had one clip, which the caller names)."""
    if not falls:
        return f"no episode of {episodes} ended"
    rows = fall_moments(falls, bin_s)
    parts = [(f"{r['clip']} " if named else "") + f"{r['from_s']:g}-{r['to_s']:g} s: {r['falls']}" for r in rows[:top]]
    rest = sum(r["falls"] for r in rows[top:])
    why = ", ".join(f"{k} {n}" for k, n in ends_by_cause(falls).items() if n)
    return (f"{len(falls)} of {episodes} episodes ended ({why}); most at " + ", ".join(parts)
            + (f"; {rest} elsewhere" if rest else ""))


PER_CLIP_MEANS = ("normalized_episode_length", "pos_err_w_m", "pos_err_l_m", "rot_err_rad", "mean_survival_s")


def evaluate_per_clip(character: Character, reference: Reference, policy: Policy, gym_cfg: GymConfig,
                      cfg: EvalConfig, progress=None, tags: list[set[str]] | None = None) -> dict:
    """:func:`evaluate` on each clip alone (``cfg.episodes`` episodes each, restarts within the clip),
    and ``overall``: each figure averaged over the clips by their sampling weights, as training draws
    its starts. With ``tags`` (each clip's, as the database has them), also ``per_tag`` (:func:`per_tag`)."""
    per_clip = []
    for c, name in enumerate(reference.names):
        res = evaluate(character, reference.only(c), policy, gym_cfg, cfg)
        per_clip.append({"clip": name, "weight": float(reference.weights[c]), **res})
        if progress is not None:
            progress(f"  {c + 1:3d}/{len(reference.names)} {name:<32} {per_clip_line(res)}")
    out = {"episodes_per_clip": cfg.episodes, "seed": cfg.seed, "max_seconds": cfg.max_seconds,
           "overall_weighting": "clip sampling weights (durations)", "overall": weighted_figures(per_clip),
           "per_clip": per_clip}
    if tags is not None:
        out["per_tag"] = per_tag(per_clip, tags)
    return out


def weighted_figures(rows: list[dict]) -> dict:
    """The figures of ``rows`` (one a clip, each with its ``weight``) averaged by those weights."""
    w = [r["weight"] / sum(r["weight"] for r in rows) for r in rows]
    out = {k: round(sum(wi * r[k] for wi, r in zip(w, rows, strict=True)), 4) for k in PER_CLIP_MEANS}
    out["survival"] = {t: round(sum(wi * r["survival"][t] for wi, r in zip(w, rows, strict=True)), 4)
                       for t in rows[0]["survival"]}
    return out


def per_tag(per_clip: list[dict], tags: list[set[str]]) -> dict[str, dict]:
    """For each tag that two or more clips carry but not all of them (one clip's tag is its own row,
    and every clip's is ``overall``): how many clips, and their figures averaged by their sampling
    weights (:func:`weighted_figures`), in the order of the tags' names."""
    if len(tags) != len(per_clip):
        raise ValueError(f"{len(tags)} clips' tags for {len(per_clip)} clips")
    out = {}
    for tag in sorted(set().union(*tags)):
        rows = [r for r, t in zip(per_clip, tags, strict=True) if tag in t]
        if 2 <= len(rows) < len(per_clip):
            out[tag] = {"clips": len(rows), **weighted_figures(rows)}
    return out


def per_clip_line(res: dict) -> str:
    """One clip's figures on one line."""
    s = res["survival"]
    return (f"ep.len {res['normalized_episode_length']:.3f}  "
            + "  ".join(f"S{k[:-1]} {v:.2f}" for k, v in s.items())
            + f"  pos {100 * res['pos_err_l_m']:.1f} cm  rot {res['rot_err_rad']:.3f} rad")


def _accumulate(character: Character, sim: BodyState, kin: BodyState, ok: torch.Tensor, err_w, err_l, err_r,
                count) -> None:
    """Add this frame's tracking errors of the characters in ``ok``."""
    w = (sim.pos - kin.pos).norm(dim=-1).mean(-1)
    lp_s, lp_k = local(sim).pos_l, local(kin).pos_l
    lo = (lp_s - lp_k).norm(dim=-1).mean(-1)
    rs, _ = joint_targets(character, sim)
    rk, _ = joint_targets(character, kin)
    r = quat_angle(rs, rk).mean(-1)
    m = ok.double()
    err_w += m * w.double()
    err_l += m * lo.double()
    err_r += m * r.double()
    count += m


def _restart_finished_clips(shard: GymShard, reference: Reference) -> None:
    """Put characters whose non-cyclic clip ended at a new random reference frame (clock runs on)."""
    ended = ~reference.cyclic[shard.clip] & (shard.t >= reference.clip_len[shard.clip] - 1)
    idx = torch.nonzero(ended).flatten()
    shard.reset(idx)
