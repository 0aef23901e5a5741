"""``supertrack bench control``: how fast the motion-matching controller searches, and how closely it
follows the player (paper §4.3).

A scripted player (:class:`~supertrack.control.matcher.RandomPlayer`, seeded) drives the controller
for ``seconds``. Every search is timed (the database's one matrix-vector product over every row, and
the argmin), and so is each whole control step (the search's query, the inertialised pose). The
baseline of the ratio, measured in the same run on the same queries: the naive search that the
matrix-vector product replaces, ``torch.cdist`` from the scaled query to every row, then argmin.

The follow error compares, frame by frame, the controller's ground velocity (the database's root
motion, as the character is moved) with the stick's, and its facing with the facing asked for, over
the frames at least ``settle_s`` after the stick last changed (the desired trajectory's halflife is
0.27 s, so it has come most of the way by then); a stop counts, its asked velocity 0.
"""

from __future__ import annotations

import math
import statistics
import time

import torch

from supertrack.bench.machine import machine_info
from supertrack.control.features import MatchConfig
from supertrack.control.matcher import MotionMatcher, RandomPlayer
from supertrack.errors import SupertrackError
from supertrack.mocap.skeleton import Clip


def _ms(values: list[float]) -> dict[str, float]:
    """``median``, ``p99`` and ``max`` of durations in seconds, in milliseconds."""
    ordered = sorted(values)
    p99 = ordered[min(len(ordered) - 1, math.ceil(0.99 * len(ordered)) - 1)]
    return {"median": 1e3 * statistics.median(ordered), "p99": 1e3 * p99, "max": 1e3 * ordered[-1]}


def angle_error(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``|a - b|`` of angles (radians), wrapped into ``[0, pi]``."""
    return (torch.remainder(a - b + math.pi, 2 * math.pi) - math.pi).abs()


def follow_errors(vel: torch.Tensor, want_vel: torch.Tensor, yaw: torch.Tensor, want_yaw: torch.Tensor,
                  settled: torch.Tensor) -> dict[str, float]:
    """The follow figures over the ``settled`` frames ``[F]`` (bool) of the controller's ground velocity
    ``vel [F, 2]`` and facing ``yaw [F]`` against the player's ``want_vel [F, 2]`` and ``want_yaw [F]``:
    velocity error (m/s, the vector's), speed error (m/s) and facing error (degrees), mean and median."""
    if not bool(settled.any()):
        raise SupertrackError("bench control: no settled frames (run longer, or a shorter --settle)")
    v = (vel - want_vel).norm(dim=-1)[settled]
    s = (vel.norm(dim=-1) - want_vel.norm(dim=-1)).abs()[settled]
    f = torch.rad2deg(angle_error(yaw, want_yaw))[settled]
    return {"velocity_error_m_s": {"mean": float(v.mean()), "median": float(v.median())},
            "speed_error_m_s": {"mean": float(s.mean()), "median": float(s.median())},
            "facing_error_deg": {"mean": float(f.mean()), "median": float(f.median())}}


def bench_control(clips: list[Clip], cfg: MatchConfig, seconds: float = 120.0, seed: int = 0,
                  search_every: int = 10, settle_s: float = 1.0, player=None) -> dict:
    """Drive a controller on ``clips`` for ``seconds`` and measure it; see the module docstring.
    ``player``: what asks for ``(velocity [2], facing)`` each frame (default the seeded RandomPlayer)."""
    if seconds <= 0 or settle_s < 0:
        raise SupertrackError(f"bench control: --seconds ({seconds:g}) above 0 and --settle ({settle_s:g}) 0 or more")
    t0 = time.perf_counter()
    matcher = MotionMatcher(clips, cfg, search_every=search_every)
    build_s = time.perf_counter() - t0
    db = matcher.db
    search, queries, search_s = db.search, [], []

    def timed(query: torch.Tensor):
        queries.append(query.clone())
        start = time.perf_counter()
        out = search(query)
        search_s.append(time.perf_counter() - start)
        return out

    db.search = timed  # the instance's: the controller calls it as always
    player = player or RandomPlayer(seed, fps=matcher.fps)
    frames = int(round(seconds * matcher.fps))
    vel, want_vel, yaw, want_yaw, since, step_s = [], [], [], [], [], []
    held, last = 0, None
    try:
        for _ in range(frames):
            asked_vel, asked_yaw = player()
            same = last is not None and torch.equal(asked_vel, last[0]) and torch.equal(asked_yaw, last[1])
            held, last = (held + 1 if same else 0), (asked_vel, asked_yaw)
            start = time.perf_counter()
            matcher.step(asked_vel, asked_yaw)
            step_s.append(time.perf_counter() - start)
            vel.append(matcher.vel.clone())
            yaw.append(matcher.yaw.clone())
            want_vel.append(asked_vel)
            want_yaw.append(asked_yaw)
            since.append(held)
    finally:
        db.search = search
    naive_s = []
    rows = db.features
    for q in queries:
        start = time.perf_counter()
        scaled = (q.float() - db.mean) * db.scale
        int(torch.cdist(scaled[None], rows)[0].argmin())
        naive_s.append(time.perf_counter() - start)
    settled = torch.tensor(since) >= int(round(settle_s * matcher.fps))
    searches = _ms(search_s)
    naive = _ms(naive_s)
    return {
        "benchmark": "control",
        "clips": [c.name for c in clips],
        "rows": len(rows),
        "seconds": seconds,
        "seed": seed,
        "search_every": search_every,
        "build_s": build_s,
        "searches": len(search_s),
        "search_ms": searches,
        "naive_search_ms": naive,
        "ratio": naive["median"] / max(searches["median"], 1e-9),
        "step_ms": _ms(step_s),
        "jumps_per_s": matcher.jumps / seconds,
        "settle_s": settle_s,
        "settled_frames": int(settled.sum()),
        "frames": frames,
        **follow_errors(torch.stack(vel), torch.stack(want_vel), torch.stack(yaw), torch.stack(want_yaw), settled),
        "machine": machine_info(torch.get_num_threads()),
    }
