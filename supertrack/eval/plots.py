"""The figures a person looks at: the survival curve S(t), the training curves, and per-clip bars."""

from __future__ import annotations

import json
import textwrap
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

LOSS_GROUPS = ("world_model", "policy", "ppo")
DIAGNOSTICS = ("grad_norm", "step_factor", "lr_factor", "window_grad", "fresh_")


def plot_survival(curves: dict[str, dict], path: str | Path) -> Path:
    """S(t) of one or more evaluations (``{label: eval result}``), like the paper's Fig. 4."""
    fig, ax = plt.subplots(figsize=(6, 4))
    for label, res in curves.items():
        dt = res["survival_curve_dt_s"]
        t = [dt * (i + 1) for i in range(len(res["survival_curve"]))]
        ax.plot(t, res["survival_curve"], label=f"{label} (n={res['episodes']})")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("fraction of characters alive, S(t)")
    ax.set_ylim(-0.02, 1.02)
    ax.grid(alpha=0.3)
    ax.legend()
    ax.set_title("survival from random reference starts, deterministic policy")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return Path(path)


def plot_boxes(result: dict, path: str | Path) -> Path:
    """Normalised episode length against the thrown boxes' mass, one line a run (the paper's Fig. 13)."""
    fig, ax = plt.subplots(figsize=(6, 4))
    for r in result["runs"]:
        rows = r["masses"]
        ax.errorbar([x["mass_kg"] for x in rows], [x["normalized_episode_length"] for x in rows],
                    yerr=[x["normalized_episode_length_ci95"] for x in rows], marker="o", capsize=3,
                    label=f"{r['algorithm']}: {Path(r['run']).name} (iteration {r['iteration']})")
    b = result["box"]
    ax.set_xlabel(f"box mass (kg): {b['size_m']:g} m cubes at {b['speed_m_s']:g} m/s every {b['every_s']:g} s")
    ax.set_ylabel("normalised episode length")
    ax.set_ylim(-0.02, 1.02)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(f"thrown boxes, {result['episodes']} episodes of {result['max_seconds']:g} s each")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return Path(path)


def read_metrics(path: str | Path) -> list[dict]:
    rows = []
    for line in Path(path).read_text().splitlines():
        if line.strip():
            rows.append(json.loads(line))
    return rows


def plot_training(metrics: str | Path, path: str | Path) -> Path:
    """Normalised episode length and every loss term, against wall-clock minutes and iterations."""
    rows = read_metrics(metrics)
    if not rows:
        raise ValueError(f"{metrics} holds no rows")
    it = [r["iteration"] for r in rows]
    minutes = [r["seconds"] / 60 for r in rows]
    fig, axes = plt.subplots(2, 2, figsize=(11, 7))
    nel = [r["normalized_episode_length"] for r in rows]
    axes[0, 0].plot(minutes, nel)
    axes[0, 0].set_xlabel("wall-clock (min)")
    axes[0, 1].plot(it, nel)
    axes[0, 1].set_xlabel("iteration")
    for ax in axes[0]:
        ax.set_ylabel("normalised episode length (gym, with noise)")
        ax.set_ylim(0, 1.02)
        ax.grid(alpha=0.3)
    # One panel per network's loss terms ("world_model/", "policy/"; a PPO run's "ppo/"), without the
    # diagnostics logged beside them (gradient norms, step factors, fresh-window errors).
    groups = [g for g in LOSS_GROUPS if any(k.startswith(g + "/") for k in rows[0])][:2]
    for ax in axes[1, len(groups):]:
        ax.axis("off")
    for ax, group in zip(axes[1], groups, strict=False):
        prefix = group + "/"
        keys = sorted(k for k in rows[0] if k.startswith(prefix) and not any(d in k for d in DIAGNOSTICS))
        for key in keys:
            ax.plot(it, [r[key] for r in rows], label=key[len(prefix):])
        if all(r[k] > 0 for r in rows for k in keys):
            ax.set_yscale("log")
        ax.set_xlabel("iteration")
        ax.set_ylabel(f"{group.replace('_', ' ')} loss terms (unweighted)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, ncol=2)
    fig.suptitle(f"training: {Path(metrics).parent.name}")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)


def plot_compare(runs: dict[str, tuple[str | Path, dict]], path: str | Path, title: str) -> Path:
    """``{label: (metrics.jsonl, eval result)}``: normalised episode length of each run's gym
    episodes against wall-clock time, with its final evaluation (deterministic policy, 95%
    interval) as a point at the end."""
    fig, ax = plt.subplots(figsize=(8, 5))
    for i, (label, (metrics, ev)) in enumerate(runs.items()):
        color = f"C{i}"
        rows = read_metrics(metrics)
        minutes = [r["seconds"] / 60 for r in rows]
        ax.plot(minutes, [r["normalized_episode_length"] for r in rows], color=color,
                label=f"{label}: training episodes (with exploration noise)")
        ax.errorbar([minutes[-1] if minutes else 0.0], [ev["normalized_episode_length"]],
                    yerr=[ev["normalized_episode_length_ci95"]], fmt="o", color=color, capsize=4,
                    label=f"{label}: evaluation {ev['normalized_episode_length']:.3f}")
    ax.set_xlabel("wall-clock training time (min)")
    ax.set_ylabel("normalised episode length")
    ax.set_ylim(0, 1.02)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="upper left")
    ax.set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)


def plot_learning(curves: dict[str, list[dict]], path: str | Path, title: str) -> Path:
    """Evaluation against training minutes for each seed: normalised episode length (solid) and
    survival at 10 s (dashed), and the joint rotation error below."""
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(7, 6), sharex=True, gridspec_kw={"height_ratios": [2, 1]})
    for i, (name, curve) in enumerate(curves.items()):
        color = f"C{i}"
        t = [p["minutes"] for p in curve]
        top.plot(t, [p["normalized_episode_length"] for p in curve], "o-", color=color, label=f"{name} ep. length")
        top.plot(t, [p["survival_10s"] for p in curve], "s--", color=color, alpha=0.6, label=f"{name} S(10 s)")
        bottom.plot(t, [p["rot_err_rad"] for p in curve], "o-", color=color, label=name)
    top.set_title(title, fontsize=9)
    return _save_minutes_figure(fig, top, bottom, path, "evaluation (deterministic)")


def _save_minutes_figure(fig, top, bottom, path: str | Path, top_label: str) -> Path:
    """Label, grid and save a two-panel figure against training minutes (evaluation above, joint
    rotation error below)."""
    top.set_ylabel(top_label)
    top.set_ylim(-0.02, 1.02)
    top.grid(alpha=0.3)
    top.legend(fontsize=7, ncol=2)
    bottom.set_ylabel("joint rotation error (rad)")
    bottom.set_xlabel("training minutes (wall-clock, compile included)")
    bottom.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return Path(path)


def plot_experiment(summaries: dict[str, list[dict]], path: str | Path, title: str, claim: str,
                    levels: dict[str, dict] | None = None) -> Path:
    """An experiment's variants against training minutes: each variant's median over seeds of the
    normalised episode length (solid; its worst seed dashed when there are several) and of the
    joint rotation error below; the paper's claim under the title. ``levels``: figures drawn as
    horizontal lines (a zero-shot evaluation)."""
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(7, 6), sharex=True, gridspec_kw={"height_ratios": [2, 1]})
    for label, f in (levels or {}).items():
        top.axhline(f["normalized_episode_length"], color="k", linestyle=":", label=label)
        bottom.axhline(f["rot_err_rad"], color="k", linestyle=":", label=label)
    for i, (label, rows) in enumerate(summaries.items()):
        color, t = f"C{i}", [r["minutes"] for r in rows]
        top.plot(t, [r.get("normalized_episode_length_median") for r in rows], "o-", color=color, label=label)
        if any(r["seeds"] > 1 for r in rows):
            top.plot(t, [r.get("normalized_episode_length_worst") for r in rows], "--", color=color, alpha=0.6,
                     label=f"{label}, worst seed")
        bottom.plot(t, [r.get("rot_err_rad_median") for r in rows], "o-", color=color, label=label)
    top.set_title(f"{title}\n" + textwrap.fill(f"paper: {claim}", 100), fontsize=8)
    return _save_minutes_figure(fig, top, bottom, path, "episode length (eval, median)")


def plot_compare_per_clip(results: dict[str, dict], path: str | Path, title: str, claim: str) -> Path:
    """Per-clip bars of several methods' ``evaluate_per_clip`` results: normalised episode length
    (solid) and S(10 s) (hatched) of each clip, one colour a method."""
    clips = [r["clip"] for r in next(iter(results.values()))["per_clip"]]
    fig, ax = plt.subplots(figsize=(max(6.0, 1.2 * len(clips) + 2), 4.5))
    width = 0.8 / (2 * len(results))
    for i, (label, res) in enumerate(results.items()):
        rows = {r["clip"]: r for r in res["per_clip"]}
        for j, (key, hatch) in enumerate((("normalized_episode_length", None), ("10s", "//"))):
            values = [rows[c][key] if key in rows[c] else rows[c]["survival"].get(key, 0.0) for c in clips]
            offset = (2 * i + j - (2 * len(results) - 1) / 2) * width
            ax.bar([x + offset for x in range(len(clips))], values, width, color=f"C{i}", hatch=hatch,
                   alpha=1.0 if hatch is None else 0.6,
                   label=f"{label}: {'episode length' if hatch is None else 'S(10 s)'}")
    ax.set_xticks(range(len(clips)), clips, rotation=30, ha="right", fontsize=8)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("evaluation per clip (deterministic)")
    ax.grid(alpha=0.3, axis="y")
    ax.legend(fontsize=7)
    ax.set_title(f"{title}\n" + textwrap.fill(f"paper: {claim}", 100), fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return Path(path)


def plot_per_clip(result: dict, path: str | Path, title: str) -> Path:
    """Bars per clip of an ``evaluate_per_clip`` result: normalised episode length, S(10 s) and
    S(60 s) (those within its horizon), with the weighted overall figures as the last group."""
    rows = [(r["clip"], r["normalized_episode_length"], r["survival"]) for r in result["per_clip"]]
    rows.append(("overall (weighted)", result["overall"]["normalized_episode_length"], result["overall"]["survival"]))
    series = [("normalised episode length", [r[1] for r in rows])]
    series += [(f"S({t[:-1]} s)", [r[2][t] for r in rows]) for t in ("10s", "60s") if t in rows[0][2]]
    fig, ax = plt.subplots(figsize=(max(6.0, 0.7 * len(rows) + 2), 4.5))
    width = 0.8 / len(series)
    for i, (label, values) in enumerate(series):
        ax.bar([x + (i - (len(series) - 1) / 2) * width for x in range(len(rows))], values, width, label=label)
    ax.set_xticks(range(len(rows)), [r[0] for r in rows], rotation=40, ha="right", fontsize=8)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("evaluation (deterministic)")
    ax.grid(alpha=0.3, axis="y")
    ax.legend(fontsize=8, ncol=len(series), loc="lower center", bbox_to_anchor=(0.5, 1.0), frameon=False)
    ax.set_title(title, fontsize=9, pad=22)  # above the legend, which sits above the bars, not on them
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return Path(path)
