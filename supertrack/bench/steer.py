"""``supertrack bench steer``: how closely the simulated character follows a steered controller, and the
player, with and without the anchor that pulls the controller onto it (paper §4.3).

The scripted player of ``control record`` (:class:`~supertrack.control.matcher.RandomPlayer`, seeded)
steers a motion-matching controller; a run's policy tracks it in MuJoCo
(:class:`~supertrack.control.live.SteeredCharacter`), once with no anchor and once with each anchor
half-life asked for, the same player each time. Per frame: the gap between the simulated root and the
controller's (on the ground, and in heading), and, over the frames at least ``settle_s`` after the
stick last changed, how well the character does what the player asks. Its velocity is its root's
ground displacement over the last half second (the hips sway within a stride), its facing the
controller's facing turned by the heading between the two roots; frames within half a second of a
fall's restart are left out. A fall puts the character back into the controller's pose (the gap is
0 there), as on the page.
"""

from __future__ import annotations

import math
import statistics

import torch

from supertrack.bench.control import follow_errors
from supertrack.bench.machine import machine_info
from supertrack.control.matcher import RandomPlayer
from supertrack.errors import SupertrackError

VELOCITY_WINDOW_S = 0.5


def _spread(values: list[float]) -> dict[str, float]:
    """``median``, ``p95`` and ``max`` of ``values``."""
    ordered = sorted(values)
    p95 = ordered[min(len(ordered) - 1, math.ceil(0.95 * len(ordered)) - 1)]
    return {"median": statistics.median(ordered), "p95": p95, "max": ordered[-1]}


def steer_once(live, seconds: float, player: RandomPlayer, settle_s: float = 1.0) -> dict:
    """Drive ``live`` (a :class:`~supertrack.control.live.SteeredCharacter`) with ``player`` for
    ``seconds`` and measure it; see the module docstring."""
    fps = live.fps
    window = int(round(VELOCITY_WINDOW_S * fps))
    frames = int(round(seconds * fps))
    settle = int(round(settle_s * fps))
    gap_m, gap_deg, vel, want_vel, yaw, want_yaw, usable = [], [], [], [], [], [], []
    roots: list[torch.Tensor] = []
    held, last, since_restart = 0, None, 0
    for _ in range(frames):
        asked_vel, asked_yaw = player()
        same = last is not None and torch.equal(asked_vel, last[0]) and torch.equal(asked_yaw, last[1])
        held, last = (held + 1 if same else 0), (asked_vel, asked_yaw)
        live.ask(asked_vel, asked_yaw)
        alive = live.step()
        since_restart = since_restart + 1 if alive else 0
        root = live.shard.sim.pos[0, 0, :2].double()
        roots.append(root)
        distance, angle = live.gap()
        gap_m.append(distance)
        gap_deg.append(abs(math.degrees(angle)))
        back = roots[-1 - window] if len(roots) > window else root
        vel.append((root - back) / VELOCITY_WINDOW_S)
        yaw.append(live.reference.matcher.yaw.double() + angle)
        want_vel.append(asked_vel.double())
        want_yaw.append(torch.as_tensor(asked_yaw, dtype=torch.float64))
        usable.append(held >= settle and since_restart >= window)
    settled = torch.tensor(usable)
    return {
        "anchor_halflife_s": live.anchor_halflife,
        "falls": live.falls,
        "falls_per_min": live.falls / (seconds / 60.0),
        "gap_m": _spread(gap_m),
        "gap_deg": _spread(gap_deg),
        "settled_frames": int(settled.sum()),
        "frames": frames,
        **follow_errors(torch.stack(vel), torch.stack(want_vel), torch.stack(yaw), torch.stack(want_yaw), settled),
    }


def bench_steer(make_live, halflives: list[float], seconds: float = 60.0, player_seed: int = 1,
                settle_s: float = 1.0, progress=None) -> dict:
    """:func:`steer_once` with no anchor and then with each of ``halflives`` (seconds); ``make_live(h)``
    gives a fresh steered character with anchor half-life ``h`` (None: none), ``player_seed`` the same
    player for each."""
    if seconds <= 0 or settle_s < 0:
        raise SupertrackError(f"bench steer: --seconds ({seconds:g}) above 0 and --settle ({settle_s:g}) 0 or more")
    if any(h <= 0 for h in halflives):
        raise SupertrackError(f"bench steer: anchor half-lives {halflives} must be above 0 (no anchor is always run)")
    arms = []
    for h in [None, *halflives]:
        live = make_live(h)
        arms.append(steer_once(live, seconds, RandomPlayer(player_seed, fps=live.fps), settle_s))
        if progress is not None:
            progress(describe(arms[-1]))
    return {"benchmark": "steer", "seconds": seconds, "player_seed": player_seed, "settle_s": settle_s,
            "velocity_window_s": VELOCITY_WINDOW_S, "arms": arms, "machine": machine_info(torch.get_num_threads())}


def describe(arm: dict) -> str:
    """One line of an arm's figures."""
    h = arm["anchor_halflife_s"]
    g, d = arm["gap_m"], arm["gap_deg"]
    v, f = arm["velocity_error_m_s"], arm["facing_error_deg"]
    return (f"{'no anchor' if h is None else f'anchor {h:g} s'}: {arm['falls']} falls; gap to the controller "
            f"{g['median']:.2f} m median, {g['p95']:.2f} p95, {g['max']:.2f} max, heading {d['median']:.1f} deg "
            f"median, {d['p95']:.1f} p95, {d['max']:.1f} max; the character against the player "
            f"({arm['settled_frames']:,} settled frames): velocity error {v['mean']:.2f} m/s mean, facing error "
            f"{f['mean']:.1f} deg mean ({f['median']:.1f} median)")
