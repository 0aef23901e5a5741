"""``supertrack``: the command line. Each subcommand is a short function over the library.

Bad input is reported as one line on stderr with exit status 2 (no traceback); commands that
measure something print one JSON object as their last line with ``--json``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import statistics
import sys
from collections.abc import Callable
from pathlib import Path

from supertrack.errors import SupertrackError
from supertrack.names import file_part

DEFAULT_DATA = "deepmimic:walk"
RUN_DEFINING = ("data", "preset", "seed", "characters")  # fixed by a run's config.yaml: refused with --resume
RESUME_FIXED = ("data", "character", "preset", "seed", "gym.seed", "gym.characters")  # the same, as --set keys


def _clip_names(names: list[str], shown: int = 6) -> str:
    """Clip names for a progress line: all of a few, the first ``shown`` and a count of many."""
    if len(names) <= shown:
        return ", ".join(names)
    return f"{len(names)} clips ({', '.join(names[:shown])}, ...)"


def _print_json(obj: dict) -> None:
    print(json.dumps(obj), flush=True)


def _print_eval(result: dict, as_json: bool) -> None:
    """The one-line summary of an evaluation, then its JSON with ``--json``."""
    s = result["survival"]
    print(f"normalised episode length {result['normalized_episode_length']:.3f} "
          f"(+-{result['normalized_episode_length_ci95']:.3f}); survival "
          + ", ".join(f"{k} {v:.2f}" for k, v in s.items())
          + f"; position error {result['pos_err_w_m']:.3f} m world, {result['pos_err_l_m']:.3f} m local; "
          f"joint rotation error {result['rot_err_rad']:.3f} rad")
    if "falls" in result:
        from supertrack.eval.evaluate import falls_line

        print("where: " + falls_line(result["falls"], result["episodes"]))
    if as_json:
        _print_json(result)


# -- data ------------------------------------------------------------------------------------
def cmd_data_inspect(args: argparse.Namespace) -> None:
    from supertrack.mocap.database import clip_summary, load_database

    db = load_database(args.paths, units=args.units)
    rows = [clip_summary(c) for c in db.clips]
    for r in rows:
        print(f"{r['clip']:<28} {r['frames_60hz']:>7} frames @60Hz  src {r['source_fps']:>7.3f} fps  "
              f"{r['duration_s']:>8.2f} s  {r['joints']:>3} joints  units {r['units']:<4} {r['up'].upper()}-up "
              f"{'cyclic' if r['cyclic'] else 'once':<6} height {r['height_m']:.2f} m")
    if args.json:
        _print_json({"clips": rows, "kind": db.kind, "total_frames_60hz": db.num_frames})


def cmd_data_character(args: argparse.Namespace) -> None:
    from supertrack.character.registry import describe, get_character
    from supertrack.mocap.database import load_database

    db = load_database(args.data, units=args.units)
    d = describe(get_character(args.character, db), list(db.skeleton.names))
    print(f"{d['character']}: {d['skeleton_joints']} skeleton joints -> {d['bodies']} bodies, {d['joints']} joints "
          f"({d['hinges']} hinges), {d['mass_kg']} kg, shapes {d['shapes']}; dropped: {', '.join(d['dropped']) or '-'}")
    if args.json:
        _print_json(d)


# -- shared set-up ---------------------------------------------------------------------------
def _setup_threads(threads: int | None) -> int:
    import torch

    threads = threads or os.cpu_count() or 1
    torch.set_num_threads(max(1, threads))
    return threads


def build_world(data: str | list[str], characters: int, threads: int, seed: int = 0,
                character: str = "auto", units: str | None = None, max_frames: int = 512, compile: bool = False,
                **gym_settings):
    """Database, character, reference and gym for a data spec (``gym_settings``: more GymConfig fields)."""
    from supertrack.character.reference import build_reference
    from supertrack.character.registry import get_character
    from supertrack.mocap.database import load_database
    from supertrack.sim.gym import Gym
    from supertrack.sim.step import GymConfig

    db = load_database(data, units=units)
    char = get_character(character, db)
    ref = build_reference(db.clips, char, db.weights)
    gym = Gym(char, ref, GymConfig(characters=characters, threads=threads, seed=seed, max_frames=max_frames,
                                   compile=compile, **gym_settings))
    return db, char, ref, gym


# -- bench -----------------------------------------------------------------------------------
def cmd_bench_gym(args: argparse.Namespace) -> None:
    from supertrack.bench.gym import bench_gym
    from supertrack.sim.step import GymConfig

    threads = args.threads or os.cpu_count() or 1
    _setup_threads(1)  # the gym's tensors are small: torch's own threads would only compete with MuJoCo's
    world = _with_world(GymConfig(), args)
    _, char, _, gym = build_world(args.data, args.characters, threads, character=args.character,
                                  compile=not args.no_compile, terrain=world.terrain, boxes=world.boxes)
    print(f"bench gym: {char.name}, {args.characters} characters, {threads} threads, {args.seconds:.0f} s"
          + _world_tag(world).replace("_", ", "), flush=True)
    result = bench_gym(gym, args.seconds)
    result.update(terrain=dataclasses.asdict(world.terrain), boxes=dataclasses.asdict(world.boxes))
    print(f"gym {result['samples_per_s']:,.0f} samples/s, raw MuJoCo {result['raw_physics_samples_per_s']:,.0f}"
          f" samples/s, ratio {result['ratio']:.3f}, zero-policy normalised episode length "
          f"{result['normalized_episode_length']}")
    t = result["shard_ms_per_step"]
    print(f"a shard's step: {t['python']:.2f} ms Python, {t['physics']:.2f} ms MuJoCo, {t['waiting']:.2f} ms waiting "
          f"for its turn, {t['idle']:.2f} ms idle while the other shard finished")
    if args.json:
        _print_json(result)


# -- train ----------------------------------------------------------------------------------
def _prepare_run(args: argparse.Namespace, load, fresh):
    """The config, character and reference of a training command: ``load(path)`` the run's own
    config with ``--resume``, else ``fresh()``; ``--set`` overrides on top; a budget required."""
    from supertrack.character.reference import build_reference
    from supertrack.character.registry import get_character
    from supertrack.learn.config import apply_overrides
    from supertrack.mocap.database import load_database

    out = Path(args.out)
    if args.resume:
        if not (out / "config.yaml").exists():
            raise SupertrackError(f"--resume: {out} holds no run (no config.yaml)")
        fixed = [f"--{name}" for name in RUN_DEFINING if getattr(args, name, None) is not None]
        fixed += [f"--set {item}" for item in args.set or [] if item.partition("=")[0].strip() in RESUME_FIXED]
        if fixed:
            raise SupertrackError(f"--resume continues {out} as its config.yaml says: {', '.join(fixed)} cannot "
                                  "change it (drop them; --set KEY=VALUE changes other settings)")
        cfg = load(out / "config.yaml")
    else:
        if (out / "checkpoint.pt").exists():
            raise SupertrackError(f"{out} already holds a run: pass --resume to continue it, or another --out")
        cfg = fresh()
    try:
        apply_overrides(cfg, args.set or [])
    except ValueError as e:
        raise SupertrackError(str(e)) from None
    if args.minutes is None and args.iterations is None:
        raise SupertrackError("give a budget: --minutes M or --iterations N")
    db = load_database(cfg.data)
    char = get_character(cfg.character, db)
    return out, cfg, char, build_reference(db.clips, char, db.weights)


def _finish_training(trainer, args: argparse.Namespace, out) -> None:
    result = trainer.run(minutes=args.minutes, iterations=args.iterations)
    best = result.get("best_curve")
    print(f"done: {result['iterations']} iterations, {result['samples']:,} samples; checkpoint in {out}"
          + (f"; best.pt kept at training curve {best:.3f} (eval {out} --checkpoint best)" if best is not None
             else ""))
    if args.json:
        _print_json(result)


def cmd_train(args: argparse.Namespace) -> None:
    from supertrack.learn.config import fresh, load_yaml
    from supertrack.learn.trainer import Trainer

    def new_run():
        cfg = fresh(args.preset or "cpu", args.data or DEFAULT_DATA, args.seed or 0, args.characters)
        if args.init_from:
            cfg.init_from = str(Path(args.init_from).resolve())
        if args.freeze:
            cfg.freeze = args.freeze
        return cfg

    if args.resume and (args.init_from or args.freeze):
        raise SupertrackError("--resume continues a run from its own checkpoint: --init-from and --freeze start one")
    if args.ray_address is not None and not args.gatherers:
        raise SupertrackError("--ray-address is where --gatherers run: give --gatherers N too")
    gatherers = {"count": args.gatherers, "address": args.ray_address}
    args.set = [f"gym.{part}.{key}={value}" for part, keys in _world_changes(args).items()
                for key, value in keys.items()] \
        + [f"gatherers.{key}={value}" for key, value in gatherers.items() if value is not None] + (args.set or [])
    out, cfg, char, ref = _prepare_run(args, load_yaml, new_run)
    g = cfg.gatherers
    where = f" in {g.count} Ray gatherer(s)" + (f" on {g.address}" if g.address else "") if g.count else ""
    print(f"train: {char.name} on {_clip_names(ref.names)} ({ref.num_frames} frames), preset {cfg.preset}, "
          f"{cfg.gym.characters} characters{where}; run folder {out}", flush=True)
    trainer = Trainer(cfg, char, ref, out, resume=args.resume, progress=lambda m: print(m, flush=True))
    _finish_training(trainer, args, out)


def _add_world_args(p: argparse.ArgumentParser, default: str) -> None:
    """The ground's flags (``--terrain``, ...) and the thrown boxes' (``--boxes``, ...)."""
    p.add_argument("--terrain", choices=["flat", "rough"], default=None,
                   help=f"the ground: flat, or rough (a seeded heightfield, paper §4.2) (default {default})")
    p.add_argument("--terrain-amplitude", type=float, default=None, metavar="M",
                   help="rough ground's highest bump and deepest dip, m (default 0.05)")
    p.add_argument("--terrain-seed", type=int, default=None, help="rough ground's seed (default 0)")
    p.add_argument("--terrain-flat-share", type=float, default=None, metavar="SHARE",
                   help="the share of rough ground left level, in patches about gym.terrain.patch (3 m) wide "
                        "among the bumps (default 0, or a run's own)")
    p.add_argument("--boxes", type=float, default=None, metavar="KG",
                   help="throw a box of this mass at each character every --box-every seconds (paper §5.1.7; "
                        "0: none) (default: none, or a run's own)")
    p.add_argument("--box-speed", type=float, default=None, metavar="M_S", help="the throws' speed (default 5 m/s)")
    p.add_argument("--box-every", type=float, default=None, metavar="S", help="seconds between throws (default 1)")
    p.add_argument("--box-size", type=float, default=None, metavar="M", help="the cubes' side (default 0.2 m)")


def _world_changes(args: argparse.Namespace) -> dict[str, dict]:
    """The ``gym.terrain`` and ``gym.boxes`` settings that the terrain and box flags give."""
    given = {"terrain": {"kind": args.terrain, "amplitude": args.terrain_amplitude, "seed": args.terrain_seed,
                         "flat_share": args.terrain_flat_share},
             "boxes": {"mass": args.boxes, "speed": args.box_speed, "every_s": args.box_every,
                       "size": args.box_size}}
    return {part: {key: value for key, value in keys.items() if value is not None} for part, keys in given.items()}


def _with_world(gym_cfg, args: argparse.Namespace):
    """``gym_cfg`` on the ground and with the boxes the flags ask for (its own where they ask for none)."""
    from supertrack.sim.step import with_world

    return with_world(gym_cfg, **_world_changes(args))


def _world_tag(gym_cfg) -> str:
    """``""`` on flat ground with no boxes, else e.g. ``"_rough5cm"``, ``"_boxes5kg"`` (for file names)."""
    t, b = gym_cfg.terrain, gym_cfg.boxes
    tag = "" if t.kind == "flat" else (f"_{t.kind}{100 * t.amplitude:g}cm" + (f"s{t.seed}" if t.seed else "")
                                       + (f"_level{100 * t.flat_share:g}pc" if t.flat_share else ""))
    return tag + (f"_boxes{b.mass:g}kg" if b.mass > 0 else "")


# -- eval -----------------------------------------------------------------------------------
def cmd_eval(args: argparse.Namespace) -> None:
    from supertrack.eval.evaluate import EvalConfig, evaluate, evaluate_per_clip, falls_line, per_clip_line
    from supertrack.eval.run import open_run
    from supertrack.sim.step import GymConfig, zero_policy

    _setup_threads(1)
    note = None
    if args.run is None:
        if args.policy != "zero":
            raise SupertrackError("give a RUN folder (or --policy zero with --data)")
        from supertrack.character.reference import build_reference
        from supertrack.character.registry import get_character
        from supertrack.mocap.database import load_database

        db = load_database(args.data or DEFAULT_DATA)
        char = get_character("auto", db)
        ref, policy, name = build_reference(db.clips, char, db.weights), zero_policy, "zero"
        gym_cfg, tags = _with_world(GymConfig(), args), db.tags
    else:
        run = open_run(args.run, args.data, getattr(args, "checkpoint", None), world=_world_changes(args),
                       average=not args.raw_policy)
        char, ref, gym_cfg, note, tags = run.character, run.reference, run.config.gym, run.data_note, run.tags
        policy, name = (zero_policy, "zero") if args.policy == "zero" else (run.models.policy, "trained")
    if note:
        print(f"note: {note}", flush=True)
    if args.no_drift_end:
        gym_cfg = dataclasses.replace(gym_cfg, drift_m=math.inf, drift_rad=math.inf)
    cfg = EvalConfig(args.episodes, args.max_seconds, args.seed)
    head = {"policy": name, "run": args.run, "clips": ref.names, **({"data_note": note} if note else {})}
    if gym_cfg.terrain.kind != "flat":
        head["terrain"] = dataclasses.asdict(gym_cfg.terrain)
        print(f"eval: on {gym_cfg.terrain.kind} ground, amplitude {gym_cfg.terrain.amplitude:g} m, wavelength "
              f"{gym_cfg.terrain.wavelength:g} m, seed {gym_cfg.terrain.seed}"
              + (f", {gym_cfg.terrain.flat_share:g} of it level" if gym_cfg.terrain.flat_share else ""), flush=True)
    if args.no_drift_end:
        head["drift_end"] = False
    if gym_cfg.boxes.mass > 0:
        b = gym_cfg.boxes
        head["boxes"] = dataclasses.asdict(b)
        print(f"eval: a {b.mass:g} kg box ({b.size:g} m) thrown at each character every {b.every_s:g} s at "
              f"{b.speed:g} m/s from {b.distance:g} m, at the chest, from a random direction", flush=True)
    if args.per_clip:
        print(f"eval: {name} policy on each of {len(ref.names)} clips alone, {args.episodes} episodes each, up to "
              f"{args.max_seconds:.0f} s", flush=True)
        result = {**head, **evaluate_per_clip(char, ref, policy, gym_cfg, cfg, progress=lambda m: print(m, flush=True),
                                              tags=tags)}
    else:
        print(f"eval: {name} policy on {_clip_names(ref.names)}, {args.episodes} episodes, up to "
              f"{args.max_seconds:.0f} s", flush=True)
        result = {**head, **evaluate(char, ref, policy, gym_cfg, cfg, progress=lambda m: print(m, flush=True))}
    if args.run is not None and not args.no_plots:
        _eval_plots(result, args, name + _world_tag(gym_cfg))
    if args.per_clip:
        for tag, row in result["per_tag"].items():
            print(f"tag {tag:<24} ({row['clips']} clips) {per_clip_line(row)}")
        print(f"overall (weighted by clip duration): {per_clip_line(result['overall'])}")
        for row in result["per_clip"]:
            if row["falls"]:
                print(f"where, {row['clip']}: {falls_line(row['falls'], row['episodes'], top=3, named=False)}")
        if args.json:
            _print_json(result)
    else:
        _print_eval(result, args.json)


def _eval_plots(result: dict, args: argparse.Namespace, name: str) -> None:
    """The evaluation's plots in the run folder; on data the run was not trained on, of another of its
    checkpoints (``--checkpoint``) or of its trained weights (``--raw-policy``), their names say so, so the
    plots of the run's own last checkpoint are kept."""
    from supertrack.eval.plots import plot_per_clip, plot_survival, plot_training

    folder = Path(args.run)
    other = result.get("data_note") is not None  # data the run was not trained on: plots of their own
    tag = ("" if name == "trained" else f"_{name}") + (f"_{_data_tag(args.data)}" if other else "")
    if args.checkpoint:
        tag += "_" + file_part(Path(args.checkpoint).stem)
    if args.raw_policy:
        tag += "_raw"
    if args.per_clip:
        result["per_clip_png"] = str(plot_per_clip(result, folder / f"per_clip{tag}.png",
                                                   f"{name} policy of {folder.name}, each clip alone"
                                                   + (f" ({args.data})" if other else "")))
    else:
        result["survival_png"] = str(plot_survival({f"{name} policy": result}, folder / f"survival{tag}.png"))
    if (folder / "metrics.jsonl").exists() and (folder / "metrics.jsonl").stat().st_size:
        result["training_png"] = str(plot_training(folder / "metrics.jsonl", folder / "training.png"))
    print("wrote " + ", ".join(result[k] for k in ("per_clip_png", "survival_png", "training_png") if k in result))


def _steered_character(run, args: argparse.Namespace, anchor_halflife: float | None, ghost: str | None = None):
    """``run``'s character tracking a motion-matching controller on ``args.control`` (``--joints``,
    ``--search-every``), pulled onto the character with ``anchor_halflife`` (seconds; 0 or None: not):
    what `view --control`, `render --control` and `bench steer` drive."""
    from supertrack.control.live import SteeredCharacter
    from supertrack.control.matcher import MotionMatcher
    from supertrack.mocap.database import load_database

    matcher = MotionMatcher(load_database(args.control).clips, _match_config(args.joints),
                            search_every=args.search_every)
    return SteeredCharacter(run, matcher, ghost=ghost, anchor_halflife=anchor_halflife or None)


def cmd_render(args: argparse.Namespace) -> None:
    from supertrack.eval.run import open_run
    from supertrack.viz.video import render_tracking

    _setup_threads(1)
    at = None
    if args.at:
        try:
            at = [float(t) for t in args.at.split(",")]
        except ValueError:
            raise SupertrackError(f"--at {args.at!r}: seconds, comma-separated (1.0,1.2,1.4)") from None
        if not args.out.lower().endswith(".png"):
            raise SupertrackError("--at picks a strip's moments: give a .png --out")
    if args.control:
        if args.clip or at or args.start or args.data:
            raise SupertrackError("--control renders the steered controller: no --data, --clip, --start or --at")
        from supertrack.control.matcher import RandomPlayer
        from supertrack.viz.video import render_steered

        live = _steered_character(open_run(args.run, args.control, world=_world_changes(args)), args,
                                  args.anchor_halflife, args.ghost)
        matcher = live.reference.matcher
        print(f"render: {args.run} tracking a motion-matching controller on {args.control}, steered by the scripted "
              f"player (seed {args.player_seed}), -> {args.out}, {args.seconds:g} s", flush=True)
        path = render_steered(live, args.out, args.seconds, RandomPlayer(args.player_seed, fps=matcher.fps),
                              progress=lambda m: print(m, flush=True))
        print(f"wrote {path}: {live.falls} falls in {args.seconds:g} s")
        return
    run = open_run(args.run, args.data, world=_world_changes(args))
    start = f" from {args.start:g} s" if args.start else ""
    print(f"render: {args.run} -> {args.out}, {args.seconds:g} s{start}", flush=True)
    path = render_tracking(run, args.out, args.seconds, args.clip, progress=lambda m: print(m, flush=True), at=at,
                           ghost=args.ghost, start_s=args.start)
    print(f"wrote {path}")


def _add_ghost_arg(p: argparse.ArgumentParser) -> None:
    from supertrack.viz.ghost import GHOST_PLACES

    p.add_argument("--ghost", choices=GHOST_PLACES, default=None,
                   help="where the mocap ghost is drawn: on the character (moved on the ground onto the simulated "
                        "root and heading: the pose the policy tracks) or in the world, where the mocap is (on flat "
                        "ground the character drifts away from it); default: in the world for a run that sees the "
                        "drift (rough ground, unless gym.drift_on_rough=false; flat with gym.drift_on_flat), else on "
                        "the character")


def cmd_view(args: argparse.Namespace) -> None:
    import time

    from supertrack.eval.run import open_run
    from supertrack.viz.live import LiveCharacter
    from supertrack.viz.view import Viewer

    _setup_threads(1)
    if args.control and (args.data or args.clip):
        raise SupertrackError("--control steers a motion-matching controller on its database: no --data or --clip")
    run = open_run(args.run, args.control or args.data, getattr(args, "checkpoint", None), world=_world_changes(args))
    if run.data_note:
        print(f"note: {run.data_note}", flush=True)
    terrain, boxes = run.config.gym.terrain, run.config.gym.boxes
    if terrain.kind != "flat":
        print(f"view: on {terrain.kind} ground, amplitude {terrain.amplitude:g} m, seed {terrain.seed}", flush=True)
    if boxes.mass > 0:
        print(f"view: {boxes.mass:g} kg boxes, one every {boxes.every_s:g} s (the page throws one now, or stops "
              "the clock)", flush=True)
    if args.control:
        live = _steered_character(run, args, args.anchor_halflife, args.ghost)
        matcher = live.reference.matcher
        print(f"view: steering a motion-matching controller on {args.control} ({len(matcher.db.features):,} "
              "matchable frames): keys W A S D on the page (shift runs, X stops), or its buttons", flush=True)
    else:
        live = LiveCharacter(run, args.clip, ghost=args.ghost)
    viewer = Viewer(live, host=args.host, port=args.port)
    print(f"view: {args.run} ({run.algorithm}, iteration {run.iteration}) on {len(live.clips)} clip(s), live at "
          f"http://localhost:{viewer.port} (from another machine: ssh -L {viewer.port}:localhost:{viewer.port} "
          "THIS_HOST, then open that address); Ctrl-C stops", flush=True)
    t0 = time.monotonic()
    try:
        viewer.run(args.seconds)
    except KeyboardInterrupt:
        pass
    finally:
        viewer.stop()
    seconds = max(time.monotonic() - t0, 1e-9)
    print(f"view: stopped after {viewer.steps} control steps in {seconds:.1f} s ({viewer.steps / seconds:.1f} a "
          f"second; real time is {live.fps:g}), {live.falls} falls")


def cmd_render_world_model(args: argparse.Namespace) -> None:
    from supertrack.eval.run import open_run
    from supertrack.viz.video import render_world_model

    _setup_threads(1)
    if args.frames < 1:
        raise SupertrackError(f"--frames {args.frames}: one frame or more")
    path = render_world_model(open_run(args.run), args.out, frames_ahead=args.frames)
    print(f"wrote {path}")


def cmd_bench_steer(args: argparse.Namespace) -> None:
    from supertrack.bench.steer import bench_steer
    from supertrack.eval.run import open_run

    _setup_threads(1)
    try:
        halflives = [float(h) for h in args.anchor_halflife.split(",")]
    except ValueError:
        raise SupertrackError(f"--anchor-halflife {args.anchor_halflife!r}: seconds, comma-separated (0.5,1)") from None
    run = open_run(args.run, args.control)
    print(f"bench steer: {args.run} ({run.algorithm}, iteration {run.iteration}) tracking a motion-matching "
          f"controller on {args.control}, steered by the scripted player (seed {args.player_seed}) for "
          f"{args.seconds:g} s; no anchor, then anchor half-life {', '.join(f'{h:g}' for h in halflives)} s",
          flush=True)
    r = bench_steer(lambda h: _steered_character(run, args, h), halflives, args.seconds, args.player_seed,
                    args.settle, progress=lambda m: print(m, flush=True))
    print(f"machine: {r['machine']['cpu']}, {r['machine']['threads']} thread(s)")
    if args.json:
        print(json.dumps(r))


def cmd_bench_control(args: argparse.Namespace) -> None:
    from supertrack.bench.control import bench_control
    from supertrack.mocap.database import load_database

    _setup_threads(1)  # the controller runs beside the simulation on one core
    cfg = _match_config(args.joints)
    db = load_database(args.data)
    print(f"bench control: {_clip_names([c.name for c in db.clips])}, the player (seed {args.seed}) for "
          f"{args.seconds:g} s, a search every {args.search_every} frames", flush=True)
    r = bench_control(db.clips, cfg, args.seconds, args.seed, args.search_every, args.settle)
    s, n = r["search_ms"], r["naive_search_ms"]
    print(f"{r['rows']:,} rows, {r['searches']:,} searches: {s['median']:.3f} ms median, {s['p99']:.3f} p99, "
          f"{s['max']:.3f} max; naive cdist {n['median']:.3f} ms median (ratio {r['ratio']:.2f}); a whole control "
          f"step {r['step_ms']['median']:.3f} ms median, {r['step_ms']['max']:.3f} max; {r['jumps_per_s']:.2f} "
          f"jumps a second; built in {r['build_s']:.1f} s")
    v, sp, f = r["velocity_error_m_s"], r["speed_error_m_s"], r["facing_error_deg"]
    print(f"follow, {r['settled_frames']:,} of {r['frames']:,} frames at least {r['settle_s']:g} s after the stick "
          f"changed: velocity error {v['mean']:.3f} m/s mean ({v['median']:.3f} median), speed error "
          f"{sp['mean']:.3f} m/s mean, facing error {f['mean']:.1f} deg mean ({f['median']:.1f} median); "
          f"{r['machine']['cpu']}, {r['machine']['torch_threads']} thread")
    if args.json:
        _print_json(r)


def cmd_bench_identical(args: argparse.Namespace) -> None:
    from supertrack.bench.identical import compare_runs

    r = compare_runs(args.runs)
    print(f"bench identical: {r['first']} (iteration {r['iteration']:,}, {r['samples']:,} samples) against", flush=True)
    for a in r["against"]:
        parts = ", ".join(f"{p} {'equal' if v['equal'] else 'differs'}"
                          + (f" (largest difference {v['max_abs_diff']:.3g})" if not v["equal"] and "max_abs_diff" in v
                             else "") for p, v in a["parts"].items())
        print(f"  {a['run']} (iteration {a['iteration']:,}, {a['samples']:,} samples): "
              f"{'IDENTICAL' if a['identical'] else 'DIFFERENT'}: {parts}")
    if args.json:
        _print_json(r)


def cmd_bench_world_model(args: argparse.Namespace) -> None:
    from supertrack.bench.world_model import bench_world_model
    from supertrack.eval.run import open_run

    _setup_threads(1)
    run = open_run(args.run)
    print(f"bench world-model: {args.run} (iteration {run.iteration}), {args.windows} windows", flush=True)
    result = bench_world_model(run, args.windows)
    print(f"after 8 frames: {result['pos_err_m_8']:.4f} m (constant velocity {result['const_vel_pos_err_m_8']:.4f} m,"
          f" ratio {result['ratio_8']:.3f}); after 32 frames: {result['pos_err_m_32']:.4f} m "
          f"(constant velocity {result['const_vel_pos_err_m_32']:.4f} m, ratio {result['ratio_32']:.3f})")
    if args.json:
        _print_json(result)


# -- demo ---------------------------------------------------------------------------------
def demo_args(*argv: str) -> argparse.Namespace:
    """The arguments of the command line ``supertrack ARGV...``, every flag's default included: what the
    demo hands to the commands it runs, so a flag added to one of them needs nothing here."""
    return build_parser().parse_args(list(argv))


def cmd_demo(args: argparse.Namespace) -> None:
    import time

    from supertrack.mocap.database import load_database

    t0 = time.time()
    out = args.out
    print(f"demo: train SuperTrack on {args.data} until {args.minutes:g} minutes from now (cpu preset; the "
          "first run fetches the data and compiles the networks, two minutes or so of them), then evaluate it "
          "and plain PD, and render a video.\n", flush=True)
    if os.path.exists(os.path.join(out, "checkpoint.pt")):
        raise SupertrackError(f"{out} already holds a run: remove it or pass --out")
    load_database(args.data)  # the first run fetches the data here: its minutes come out of the training's
    minutes = args.minutes - (time.time() - t0) / 60.0
    if minutes <= 0.5:
        raise SupertrackError(f"fetching {args.data} took {(time.time() - t0) / 60:.1f} of the demo's "
                              f"{args.minutes:g} minutes: run it again (the data is cached now) or give --minutes")
    cmd_train(demo_args("train", "--data", args.data, "--preset", "cpu", "--minutes", repr(minutes), "--out", out,
                        "--seed", "0"))
    print("\nevaluating the trained policy (32 episodes, 10 s each at most):", flush=True)
    cmd_eval(demo_args("eval", out, "--episodes", "32", "--max-seconds", "10", "--policy", "trained", "--seed", "0"))
    print("\nand plain PD towards the mocap (the floor), on the same starts:", flush=True)
    cmd_eval(demo_args("eval", out, "--episodes", "32", "--max-seconds", "10", "--policy", "zero", "--seed", "0",
                       "--no-plots"))
    print("\nrendering 8 s of the trained character with the mocap as a ghost:", flush=True)
    cmd_render(demo_args("render", out, "--out", os.path.join(out, "tracking.mp4"), "--seconds", "8"))
    print(f"""
demo done in {(time.time() - t0) / 60:.1f} minutes. Outputs in {out}/:
  config.yaml     the resolved settings of the run
  character.xml   the simulated character (MuJoCo MJCF)
  metrics.jsonl   one line per log step: iteration, samples, normalised episode length, every loss term
  tb/             the same for TensorBoard (tensorboard --logdir {out}/tb)
  checkpoint.pt   the networks; continue with: supertrack train --out {out} --resume --minutes 30
  survival.png    S(t): the fraction of characters still up after t seconds (trained policy)
  training.png    normalised episode length and every loss term against time and iterations
  tracking.mp4    the simulated character (solid) following the mocap (the blue ghost, drawn on the
                  character: `supertrack render --ghost world` draws it where the mocap is)
What the figures mean: normalised episode length is how much of a 512-frame (8.5 s) episode the
character lasts before its head is 25 cm off the mocap's; survival S(t) is the fraction of
characters still up after t seconds; position error is the mean distance between simulated and
mocap bodies. On a 2-core CPU the walk's evaluation leaves plain PD's level between 2.5 and 5
minutes of training and was at 0.95 or more by 7.5 minutes in each of the eight seeds measured
(docs/results.md, "Learning speed"); the demo's {args.minutes:g} minutes include the fetch and the
compile (two minutes or so on a fresh machine), so on a slow machine its run can end short of that
(earlier demos with 5.75 and 6.6 minutes of training: 0.75 and 0.88): train on from here (below).
training.png shows the gym's curve, with exploration noise, which reads lower.
Watch it live in a browser: supertrack view {out}   (then open http://localhost:8080)
Train on from here with: supertrack train --out {out} --resume --minutes 15""")


# -- export: the policy as ONNX, its evaluation and its cost ----------------------------------
def cmd_export(args: argparse.Namespace) -> None:
    from supertrack.eval.run import open_run
    from supertrack.export.onnx_export import export_run

    _setup_threads(1)
    run = open_run(args.run, args.data)
    meta = export_run(run, args.out, args.precision)
    folder = os.path.dirname(os.path.abspath(args.out))
    check = meta["parity_vs_pytorch"]["reference_frames"]
    print(f"export: {args.run} (iteration {run.iteration}, {run.character.name}) -> {args.out} ({args.precision}); "
          f"beside it {os.path.basename(args.out)[:-5]}.json, reference.npz, character.xml in {folder}")
    print(f"inputs: sim_/kin_ pos, vel [N, {len(meta['bodies'])}, 3], rot [N, {len(meta['bodies'])}, 4], ang; "
          f"outputs: target_rot [N, {len(meta['joints'])}, 4], target_vel [N, {len(meta['joints'])}, 3]; "
          f"ONNX Runtime vs PyTorch on reference frames: {check['target_rot']:.1e} (rotations), "
          f"{check['target_vel']:.1e} rad/s")
    if args.json:
        _print_json({"onnx": os.path.abspath(args.out), **{k: meta[k] for k in
                     ("precision", "character", "bodies", "joint_names", "control_rate_hz", "parity_vs_pytorch")}})


def cmd_eval_onnx(args: argparse.Namespace) -> None:
    from supertrack.export.eval_onnx import evaluate_onnx

    _setup_threads(1)
    print(f"eval-onnx: {args.policy} in ONNX Runtime, {args.episodes} episodes, up to {args.max_seconds:.0f} s",
          flush=True)
    result = evaluate_onnx(args.policy, args.run, args.episodes, args.max_seconds, args.seed, args.threads,
                           progress=lambda m: print(m, flush=True))
    _print_eval(result, args.json)


def cmd_bench_inference(args: argparse.Namespace) -> None:
    from supertrack.bench.inference import bench_inference
    from supertrack.eval.run import open_run

    if args.repeats < 1:
        raise SupertrackError("--repeats must be at least 1")
    _setup_threads(1)
    run = open_run(args.run)
    print(f"bench inference: {args.run} (iteration {run.iteration}), single thread, batch 1 and 64, "
          f"{args.repeats} timed calls each", flush=True)
    result = bench_inference(run, args.repeats, progress=lambda m: print(m, flush=True))
    print(f"cpu {result['cpu']} ({', '.join(result['cpu_flags'])}); paper-size 5x1024: " + "; ".join(
        f"{v} {r['batch1_us']:.0f} us at batch 1, {r['batch64_us_per_character']:.1f} us/character at batch 64"
        for v, r in result["paper_size"].items()))
    if args.json:
        _print_json(result)


# -- PPO baseline and the comparison ---------------------------------------------------------
def cmd_baseline_ppo(args: argparse.Namespace) -> None:
    from supertrack.baseline.config import fresh, load_yaml
    from supertrack.baseline.ppo import PPOTrainer

    out, cfg, char, ref = _prepare_run(args, load_yaml, lambda: fresh(args.data or DEFAULT_DATA, args.seed or 0))
    print(f"baseline ppo: {char.name} on {_clip_names(ref.names)} ({ref.num_frames} frames), "
          f"{cfg.gym.characters} characters x {cfg.rollout_steps} steps an update"
          + (f" ({cfg.keep_fraction:.0%} of the episodes kept)" if cfg.keep_fraction < 1 else "")
          + f"; run folder {out}", flush=True)
    trainer = PPOTrainer(cfg, char, ref, out, resume=args.resume, progress=lambda m: print(m, flush=True))
    _finish_training(trainer, args, out)


def _data_tag(spec: str) -> str:
    """A short part of a file name for a data spec: its file or folder stem (``lafan1``,
    ``deepmimic_walk``), options and all."""
    base, _, options = spec.partition("#")
    stem = Path(base).stem if ("/" in base or "." in base) else base
    return file_part(stem + ("_" + options if options else ""))[:60]


def _slug(data: str) -> str:
    """A data spec as a folder name, whole (``bench`` reuses the runs already in its folder, so two
    specs must not share one: a file stem alone, as :func:`_data_tag` gives, could)."""
    return data.replace(":", "_").replace("/", "_").replace(",", "+")


def cmd_bench_compare(args: argparse.Namespace) -> None:
    from supertrack.bench.compare import compare

    out = args.out or f"runs/compare_{_slug(args.data)}_{args.minutes:g}min"
    print(f"bench compare: SuperTrack and PPO on {args.data}, {args.minutes:g} min each; folder {out}", flush=True)
    result = compare(args.data, args.minutes, args.seed, out, args.episodes, args.max_seconds,
                     progress=lambda m: print(m, flush=True))
    r = result["ratio_supertrack_over_ppo"]
    print("SuperTrack / PPO: " + ", ".join(f"{k} {v:.3g}" if v is not None else f"{k} n/a" for k, v in r.items())
          + f"; plot {result['compare_png']}")
    if args.json:
        _print_json(result)


def _iteration_note(point: dict) -> str:
    """`` (it. N)``: the training iteration of a learning curve's point, where it has one."""
    return "" if point.get("iteration") is None else f" (it. {point['iteration']:,})"


def cmd_bench_learning(args: argparse.Namespace) -> None:
    from supertrack.bench.learning import bench_learning

    out = args.out or f"runs/learning_{_slug(args.data)}_{args.minutes:g}min"
    result = bench_learning(args.data, args.minutes, args.seeds, out, args.set, args.preset, args.snapshot_minutes,
                            args.episodes, args.max_seconds, args.first_seed, method=args.method,
                            raw_policy=args.raw_policy, progress=lambda m: print(m, flush=True))
    for name, s in result["per_seed"].items():
        curve = ", ".join(f"{p['minutes']:.1f} min{_iteration_note(p)} {p['normalized_episode_length']:.3f}"
                          for p in s["curve"])
        best = (f"; best.pt (training curve {s['best']['training_curve']:.3f} at {s['best']['minutes']:.1f} min) "
                f"{s['best']['normalized_episode_length']:.3f}" if "best" in s else "")
        print(f"{name}: {curve}; first >= 0.5 at {s['minutes_to_0.5']} min, >= 0.95 at {s['minutes_to_0.95']} min"
              + best)
    finals = [s["final"] for s in result["per_seed"].values()]

    def median(key: str) -> str:
        values = [p[key] for p in finals if p[key] is not None]
        return f"{statistics.median(values):.3f}" if values else "n/a"

    print(f"final, median over {len(finals)} seeds: episode length {median('normalized_episode_length')}, "
          f"survival at 10 s {median('survival_10s')}, at 60 s {median('survival_60s')}; "
          f"wrote {result['learning_png']}")
    if args.json:
        _print_json(result)


def _add_baseline_parsers(sub, bench) -> None:
    """``baseline ppo`` and ``bench compare``."""
    base = sub.add_parser("baseline", help="baselines on the same gym").add_subparsers(
        dest="baseline_command", required=True)
    pp = base.add_parser("ppo", help="PPO (rsl_rl) with the paper's Table 3 settings; a run folder like train's")
    pp.add_argument("--data", default=None, help=f"data spec (default {DEFAULT_DATA}; not with --resume)")
    pp.add_argument("--minutes", type=float, default=None, help="wall-clock budget of this call")
    pp.add_argument("--iterations", type=int, default=None, help="PPO updates (8,192 samples each) of this call")
    pp.add_argument("--out", default="runs/ppo", help="run folder (default runs/ppo)")
    pp.add_argument("--resume", action="store_true", help="continue the run in --out from its checkpoint")
    pp.add_argument("--seed", type=int, default=None, help="random seed (default 0; not with --resume)")
    pp.add_argument("--set", action="append", metavar="KEY=VALUE",
                    help="override a setting, e.g. --set policy.lr=3e-4 --set gym.characters=128")
    pp.add_argument("--json", action="store_true", help="print a JSON object as the last line")
    pp.set_defaults(fn=cmd_baseline_ppo)

    bc = bench.add_parser("compare", help="SuperTrack and PPO, same budget each, evaluated alike; compare.png")
    _add_train_then_eval_args(bc, "compare", 30.0, "each method", 64)
    bc.add_argument("--seed", type=int, default=0, help="seed of both trainings and both evaluations")
    bc.set_defaults(fn=cmd_bench_compare)


def _add_train_then_eval_args(parser, name: str, minutes: float, trained: str, episodes: int) -> None:
    """The arguments the benchmarks that train and then evaluate share."""
    parser.add_argument("--data", default=DEFAULT_DATA, help=f"data spec (default {DEFAULT_DATA})")
    parser.add_argument("--minutes", type=float, default=minutes,
                        help=f"training time of {trained} (default {minutes:g})")
    parser.add_argument("--episodes", type=int, default=episodes, help=f"evaluation episodes (default {episodes})")
    parser.add_argument("--max-seconds", type=float, default=60.0, help="evaluation horizon (default 60)")
    parser.add_argument("--out", default=None, help=f"folder (default runs/{name}_<data>_<minutes>min)")
    parser.add_argument("--json", action="store_true", help="print a JSON object as the last line")


def _add_learning_parser(bench) -> None:
    bl = bench.add_parser("learning", help="several seeds trained with `train`, snapshots evaluated with `eval`")
    _add_train_then_eval_args(bl, "learning", 15.0, "each seed", 32)
    bl.add_argument("--seeds", type=int, default=3, help="seeds, trained one after the other (default 3)")
    bl.add_argument("--first-seed", type=int, default=0, help="the first seed (default 0)")
    bl.add_argument("--preset", default="cpu", choices=["cpu", "paper"], help="training preset (default cpu)")
    bl.add_argument("--method", default="supertrack", choices=["supertrack", "ppo"],
                    help="train SuperTrack (`train`) or the PPO baseline (`baseline ppo`) (default supertrack)")
    bl.add_argument("--set", action="append", metavar="KEY=VALUE", help="a training setting (repeatable)")
    bl.add_argument("--snapshot-minutes", type=float, default=2.5, help="minutes between snapshots (default 2.5)")
    bl.add_argument("--raw-policy", action="store_true",
                    help="evaluate the trained weights, not the average of a run with policy.ema (into evals_raw/ "
                         "and learning_raw.json: run again on trained seeds, it compares the two on the same runs)")
    bl.set_defaults(fn=cmd_bench_learning)


def _match_config(joints: str | None):
    """The motion-matching joints of ``--joints`` (five names), or LaFAN1's."""
    from supertrack.control.features import MatchConfig

    if not joints:
        return MatchConfig()
    names = [n.strip() for n in joints.split(",")]
    if len(names) != 5 or not all(names):
        raise SupertrackError(f"--joints {joints!r}: give five names, HIPS,LEFT_HIP,RIGHT_HIP,LEFT_FOOT,RIGHT_FOOT")
    return MatchConfig(*names)


def cmd_control_record(args: argparse.Namespace) -> None:
    import time

    from supertrack.control.matcher import MotionMatcher, RandomPlayer, record
    from supertrack.mocap.bvh import write_bvh
    from supertrack.mocap.database import load_database

    cfg = _match_config(args.joints)
    if args.minutes <= 0:
        raise SupertrackError(f"--minutes {args.minutes:g}: more than 0")
    db = load_database(args.data)
    t0 = time.monotonic()
    matcher = MotionMatcher(db.clips, cfg, search_every=args.search_every)
    print(f"control record: a motion-matching controller on {_clip_names([c.name for c in db.clips])} "
          f"({len(matcher.db.features):,} matchable frames), driven {args.minutes:g} min by a scripted player "
          f"(seed {args.seed})", flush=True)
    clip = record(matcher, 60.0 * args.minutes, RandomPlayer(args.seed, fps=matcher.fps), name=Path(args.out).stem,
                  progress=lambda m: print(m, flush=True))
    path = write_bvh(clip, args.out)
    print(f"wrote {path}: {clip.num_frames:,} frames at {clip.fps:g} Hz, {matcher.jumps} jumps, in "
          f"{time.monotonic() - t0:.1f} s; train on it with: supertrack train --data {path}")


def _add_experiment_parser(sub) -> None:
    from supertrack.bench.experiment import EXPERIMENTS

    listing = "; ".join(e.describe() for e in EXPERIMENTS.values())
    xp = sub.add_parser("experiment", help="one of the paper's experiments at this machine's scale",
                        description=f"Experiments, with their defaults: {listing}. Each variant is trained and "
                                    "evaluated by bench learning; NAME.json and NAME.png go into --out.")
    xp.add_argument("name", choices=list(EXPERIMENTS), help="the experiment")
    xp.add_argument("--minutes", type=float, default=None, help="training time of each variant and seed "
                                                                "(default: the experiment's, listed above)")
    xp.add_argument("--seeds", type=int, default=None, help="seeds a variant (default: the experiment's, mostly 1)")
    xp.add_argument("--data", default=None, help="data spec (default: the experiment's, mostly deepmimic:walk)")
    xp.add_argument("--episodes", type=int, default=32, help="evaluation episodes of each snapshot (default 32)")
    xp.add_argument("--set", action="append", metavar="KEY=VALUE",
                    help="a setting for every SuperTrack training of the experiment, before each variant's own (PPO "
                         "arms take only their own; repeatable)")
    xp.add_argument("--out", default=None, help="folder (default runs/experiment_<name>)")
    xp.add_argument("--json", action="store_true", help="print a JSON object as the last line")
    xp.set_defaults(fn=cmd_experiment)


def cmd_bench_train_step(args: argparse.Namespace) -> None:
    from supertrack.bench.train_step import bench_train_step

    if args.steps < 1 or args.gym_seconds <= 0:
        raise SupertrackError("bench train-step needs --steps >= 1 and --gym-seconds > 0")
    print(f"bench train-step: the {args.preset} preset's steps on {args.data or 'a synthetic motion'}", flush=True)
    try:
        r = bench_train_step(args.preset, args.data, args.steps, gym_seconds=args.gym_seconds, threads=args.threads,
                             sets=args.set, progress=lambda m: print(m, flush=True))
    except ValueError as e:  # a bad --set
        raise SupertrackError(str(e)) from None
    print(f"{r['device']}{' (' + r['cuda_device'] + ')' if r['cuda_device'] else ''}: world model "
          f"{r['world_model']['steps_per_s']} steps/s, policy {r['policy']['steps_per_s']} steps/s, "
          f"{r['iterations_per_s']} iterations/s; gym {r['gym']['samples_per_s']:,.0f} samples/s with "
          f"{r['gym']['threads']} threads; cpu {r['cpu']}")
    if args.json:
        _print_json(r)


def _number_list(text: str | None, default: tuple, kind, flag: str, unit: str, example: str, rule: str,
                 ascending: bool = False) -> tuple:
    """``default`` if ``text`` is None, else its comma-separated numbers (each ``kind``), all 0 or more
    (and in ascending order with ``ascending``); a bad list is a clear error naming ``flag``."""
    if text is None:
        return default
    try:
        values = tuple(kind(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise SupertrackError(f"{flag} {text!r}: {unit}, comma-separated (e.g. {example})") from None
    if not values or min(values) < 0 or (ascending and list(values) != sorted(values)):
        raise SupertrackError(f"{flag} {text!r}: {rule}")
    return values


def cmd_bench_gatherers(args: argparse.Namespace) -> None:
    from supertrack.bench.gatherers import COUNTS, bench_gatherers

    counts = _number_list(args.counts, COUNTS, int, "--counts", "numbers of gatherers", "0,1,2",
                          "one or more counts of 0 (in-process) or more")
    if args.minutes * 60 <= args.warmup_s:
        raise SupertrackError(f"--minutes {args.minutes:g} leaves nothing after --warmup-s {args.warmup_s:g}")
    out = args.out or f"runs/gatherers_{_slug(args.data)}"
    print(f"bench gatherers: {args.data}, {', '.join(map(str, counts))} gatherers, {args.minutes:g} min each, rates "
          f"after {args.warmup_s:g} s", flush=True)
    r = bench_gatherers(args.data, counts, args.minutes, args.warmup_s, out, args.seed, args.set,
                        progress=lambda m: print(m, flush=True))
    for run in r["runs"]:
        print(f"{run['gatherers']} gatherers: {run['iterations_per_s']:.2f} iterations/s "
              f"(x{run['iterations_ratio']}), {run['samples_per_s']:,.0f} samples/s (x{run['samples_ratio']}), "
              f"policy lag {run['policy_lag_it']} updates, {run['gatherer_restarts']} restarts")
    print(f"against {r['baseline']}, same benchmark; cpu {r['cpu']}, {r['cores']} cores; wrote {out}/gatherers.json")
    Path(out).mkdir(parents=True, exist_ok=True)
    (Path(out) / "gatherers.json").write_text(json.dumps(r, indent=1))
    if args.json:
        _print_json(r)


def cmd_bench_push(args: argparse.Namespace) -> None:
    from supertrack.bench.push import FORCES_N, bench_push
    from supertrack.eval.run import open_run

    forces = _number_list(args.forces, FORCES_N, float, "--forces", "newtons", "0,200,400",
                          "one or more sizes of 0 N or more")
    _setup_threads(1)
    run = open_run(args.run, None, args.checkpoint)
    print(f"bench push: {args.run} (iteration {run.iteration}), {args.episodes} characters a size, a push of "
          f"{args.duration:g} s on the root in a random horizontal direction 2 s in; survived = up 4 s later",
          flush=True)
    result = bench_push(run, forces, args.episodes, duration_s=args.duration, progress=lambda m: print(m, flush=True))
    print(f"largest push survived by half: {result['largest_survived_by_half_n']} N, by all: "
          f"{result['largest_survived_by_all_n']} N")
    if args.json:
        _print_json(result)


def cmd_bench_boxes(args: argparse.Namespace) -> None:
    from supertrack.bench.boxes import MASSES_KG, bench_boxes
    from supertrack.eval.plots import plot_boxes
    from supertrack.eval.run import open_run

    masses = _number_list(args.masses, MASSES_KG, float, "--masses", "kilograms", "0,2,5",
                          "one or more masses of 0 kg or more, lightest first", ascending=True)
    _setup_threads(1)
    runs = [open_run(r) for r in args.runs]
    b = runs[0].config.gym.boxes
    print(f"bench boxes: {len(runs)} run(s), {args.episodes} characters a mass, {args.max_seconds:g} s each; a box "
          f"thrown at each character every {b.every_s:g} s at {b.speed:g} m/s", flush=True)
    result = bench_boxes(runs, masses, args.episodes, args.max_seconds, progress=lambda m: print(m, flush=True))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    result["png"] = str(plot_boxes(result, out / "boxes.png"))
    (out / "boxes.json").write_text(json.dumps(result, indent=1))
    for r in result["runs"]:
        print(f"{r['run']}: the heaviest box kept at half its unhit episode length: {r['heaviest_at_half_kg']} kg")
    print(f"wrote {out / 'boxes.json'} and {result['png']}")
    if args.json:
        _print_json(result)


def cmd_experiment(args: argparse.Namespace) -> None:
    from supertrack.bench.experiment import run_experiment

    out = args.out or f"runs/experiment_{args.name}"
    result = run_experiment(args.name, out, args.minutes, args.seeds, args.data, args.episodes, args.set,
                            progress=lambda m: print(m, flush=True))
    print(f"experiment {args.name} on {result['data']}, {result['seeds']} seed(s) x {result['minutes']:g} min; "
          f"paper: {result['claim']}")
    if "per_clip" in result:  # a comparison clip by clip
        from supertrack.bench.compare import METHODS

        rows = {m: {r["clip"]: r for r in result["per_clip"][m]["per_clip"]} for m in METHODS}
        for clip in rows["supertrack"]:
            print(f"  {clip}: " + ", ".join(f"{METHODS[m]} {rows[m][clip]['normalized_episode_length']:.3f}"
                                            for m in METHODS) + " (normalised episode length)")
    for label, r in result.get("variants", {}).items():
        f = r["final"] or {}
        half = r["minutes_to_0.5_median"]
        print(f"  {label}: final episode length {f.get('normalized_episode_length_median', float('nan')):.3f} "
              f"(worst {f.get('normalized_episode_length_worst', float('nan')):.3f}), survival at 10 s "
              f"{f.get('survival_10s_median', float('nan')):.2f}, joint rotation error "
              f"{f.get('rot_err_rad_median', float('nan')):.3f} rad; "
              + (f"first >= 0.5 at {half:.2f} min" if half is not None else "never >= 0.5"))
        for seed, ol in r.get("open_loop", {}).items():
            print(f"    {seed} world model open loop: {ol['pos_err_m_8']:.4f} m after 8 frames, "
                  f"{ol.get('pos_err_m_32', float('nan')):.4f} m after 32 (x{ol['ratio_8']:.2f} of constant velocity "
                  "after 8)")
    if "base" in result:
        z = result["base"]["zero_shot"]
        print(f"  zero-shot ({result['base']['data']}, {result['base']['minutes']:g} min): episode length "
              f"{z['normalized_episode_length']:.3f}, joint rotation error {z['rot_err_rad']:.3f} rad")
    print(f"wrote {Path(out) / (args.name + '.json')} and {result['png']}")
    if args.json:
        _print_json(result)


def _add_export_parsers(sub, bench) -> None:
    """``export``, ``eval-onnx`` and ``bench inference``."""
    ex = sub.add_parser("export", help="the trained policy as one ONNX file (+ JSON sidecar, reference, MJCF)")
    ex.add_argument("run", help="run folder")
    ex.add_argument("--out", default="policy.onnx", help="ONNX file to write (default policy.onnx)")
    ex.add_argument("--precision", choices=["fp32", "int8"], default="fp32",
                    help="int8: the MLP's weights in int8, activations quantised per call (default fp32)")
    ex.add_argument("--data", default=None, help="data for reference.npz (default: the run's)")
    ex.add_argument("--json", action="store_true", help="print a JSON object as the last line")
    ex.set_defaults(fn=cmd_export)

    eo = sub.add_parser("eval-onnx", help="`supertrack eval` of an exported policy, run by ONNX Runtime")
    eo.add_argument("policy", help="policy .onnx written by `supertrack export`")
    eo.add_argument("--run", default=None, help="run folder (default: the one named in the sidecar)")
    eo.add_argument("--episodes", type=int, default=64, help="evaluation episodes (default 64)")
    eo.add_argument("--max-seconds", type=float, default=60.0, help="survival horizon (default 60)")
    eo.add_argument("--seed", type=int, default=0, help="random starts (same seed, same starts as eval)")
    eo.add_argument("--threads", type=int, default=1, help="ONNX Runtime threads (default 1)")
    eo.add_argument("--json", action="store_true", help="print a JSON object as the last line")
    eo.set_defaults(fn=cmd_eval_onnx)

    bi = bench.add_parser("inference", help="microseconds per policy call: PyTorch vs ONNX Runtime fp32/int8")
    bi.add_argument("run", help="run folder")
    bi.add_argument("--repeats", type=int, default=200, help="timed calls per figure (default 200)")
    bi.add_argument("--json", action="store_true", help="print a JSON object as the last line")
    bi.set_defaults(fn=cmd_bench_inference)


# -- parser ----------------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="supertrack", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", required=True)

    data = sub.add_parser("data", help="motion data").add_subparsers(dest="data_command", required=True)
    ins = data.add_parser("inspect", help="list clips: frames, fps, duration, joints, units, cyclic")
    ins.add_argument("paths", nargs="+", help="files, folders, globs or names such as deepmimic:walk")
    ins.add_argument("--units", choices=["m", "cm", "cmu", "inch"], help="BVH length units (default: detect)")
    ins.add_argument("--json", action="store_true", help="print a JSON object as the last line")
    ins.set_defaults(fn=cmd_data_inspect)
    dc = data.add_parser("character", help="what the character builder makes of the data's skeleton")
    dc.add_argument("data", help="data spec (file, folder, glob or name)")
    dc.add_argument("--character", default="auto", help="character (default: by data)")
    dc.add_argument("--units", choices=["m", "cm", "cmu", "inch"], help="BVH length units (default: detect)")
    dc.add_argument("--json", action="store_true", help="print a JSON object as the last line")
    dc.set_defaults(fn=cmd_data_character)

    bench = sub.add_parser("bench", help="benchmarks").add_subparsers(dest="bench_command", required=True)
    bg = bench.add_parser("gym", help="gym samples/s against raw MuJoCo stepping")
    bg.add_argument("--data", default=DEFAULT_DATA, help=f"data spec (default {DEFAULT_DATA})")
    bg.add_argument("--character", default="auto", help="character (default: by data)")
    bg.add_argument("--characters", type=int, default=256, help="characters in parallel (default 256)")
    bg.add_argument("--seconds", type=float, default=20.0, help="measuring time (default 20)")
    bg.add_argument("--threads", type=int, default=None, help="threads (default: all cores)")
    bg.add_argument("--no-compile", action="store_true", help="eager PyTorch for the per-step maths")
    bg.add_argument("--json", action="store_true", help="print a JSON object as the last line")
    _add_world_args(bg, "flat")
    bg.set_defaults(fn=cmd_bench_gym)

    tr = sub.add_parser("train", help="train a SuperTrack world model and policy")
    tr.add_argument("--data", nargs="+", default=None, metavar="SPEC",
                    help=f"data specs: files, folders, globs, deepmimic:NAMES, each with #exclude=TAGS / "
                         f"#seconds=A-B / #weight=W / #tag=TAGS / #root-above=H / #mirror (default {DEFAULT_DATA}; "
                         "not with --resume)")
    tr.add_argument("--preset", default=None, choices=["cpu", "paper"],
                    help="network and batch sizes (default cpu; not with --resume)")
    tr.add_argument("--minutes", type=float, default=None, help="wall-clock budget of this call")
    tr.add_argument("--iterations", type=int, default=None, help="iteration budget of this call")
    tr.add_argument("--out", default="runs/latest", help="run folder (default runs/latest)")
    tr.add_argument("--resume", action="store_true", help="continue the run in --out from its checkpoint")
    tr.add_argument("--seed", type=int, default=None, help="random seed (default 0; not with --resume)")
    tr.add_argument("--characters", type=int, default=None,
                    help="gym characters (default: the preset's; not with --resume)")
    tr.add_argument("--init-from", default=None, metavar="RUN",
                    help="start the networks from a trained run of the same character (transfer; --set "
                         "init_parts=world_model|policy for one of them)")
    tr.add_argument("--freeze", default=None, choices=["none", "policy-body"],
                    help="policy-body: train only the policy's last layer (fine-tuning with --init-from)")
    tr.add_argument("--set", action="append", metavar="KEY=VALUE",
                    help="override a setting, e.g. --set policy.lr=1e-4 --set keep_fraction=0.5 --set policy_lag=8")
    _add_world_args(tr, "flat; --set gym.terrain.wavelength=... and the others")
    tr.add_argument("--gatherers", type=int, default=None, metavar="N",
                    help="run the gym in N Ray actors (its characters split between them) instead of in-process; "
                         "needs pip install -e '.[ray]'; --set gatherers.threads=... and the others")
    tr.add_argument("--ray-address", default=None, metavar="ADDR",
                    help="with --gatherers, join this Ray cluster (e.g. auto, or ray://head:10001) instead of "
                         "starting a local Ray")
    tr.add_argument("--json", action="store_true", help="print a JSON object as the last line")
    tr.set_defaults(fn=cmd_train)

    ev = sub.add_parser("eval", help="survival, episode length and tracking error of a policy")
    ev.add_argument("run", nargs="?", default=None, help="run folder (optional with --policy zero)")
    ev.add_argument("--data", default=None, help="data to track (default: the run's)")
    ev.add_argument("--episodes", type=int, default=64, help="evaluation episodes (default 64)")
    ev.add_argument("--max-seconds", type=float, default=60.0, help="survival horizon (default 60)")
    ev.add_argument("--policy", choices=["trained", "zero"], default="trained", help="zero: plain PD floor")
    ev.add_argument("--seed", type=int, default=0, help="random starts (same seed, same numbers)")
    ev.add_argument("--per-clip", action="store_true",
                    help="each clip alone (--episodes each) and the duration-weighted overall figures; per_clip.png")
    ev.add_argument("--no-plots", action="store_true",
                    help="do not write survival.png (per_clip.png) / training.png")
    ev.add_argument("--checkpoint", default=None,
                    help="evaluate this checkpoint of the run instead of its last: best (RUN/best.pt, kept when "
                         "the training curve peaked), a file in RUN/snapshots/, or a path")
    ev.add_argument("--raw-policy", action="store_true",
                    help="a run trained with policy.ema is evaluated with its average of the policy's weights; this "
                         "evaluates the trained weights themselves (as the same run without the average)")
    _add_world_args(ev, "the run's own")
    ev.add_argument("--no-drift-end", action="store_true",
                    help="on rough ground (or with gym.drift_on_flat), end episodes by falls only, not also when the "
                         "root has drifted 1 m or turned 90 degrees from the reference's (paper §4.2)")
    ev.add_argument("--json", action="store_true", help="print a JSON object as the last line")
    ev.set_defaults(fn=cmd_eval)

    rd = sub.add_parser("render", help="video of the policy tracking a clip, the mocap as a ghost")
    rd.add_argument("run", help="run folder")
    rd.add_argument("--out", required=True, help="FILE.mp4 or FILE.gif, or FILE.png: a strip of moments (--at)")
    rd.add_argument("--seconds", type=float, default=10.0, help="length (default 10)")
    rd.add_argument("--data", default=None, help="data spec to track (default: the run's own)")
    rd.add_argument("--clip", default=None, help="clip name (default: the first)")
    rd.add_argument("--start", type=float, default=0.0, metavar="S",
                    help="start at this second of the clip (default 0), e.g. where `eval` says episodes end")
    rd.add_argument("--at", default=None, metavar="T1,T2,...",
                    help="with a .png --out: the strip's moments in seconds (default four, evenly to --seconds)")
    _add_ghost_arg(rd)
    rd.add_argument("--control", default=None, metavar="SPEC",
                    help="render the character tracking a motion-matching controller on this locomotion database, "
                         "steered by the scripted player of `control record` (the ghost: the controller's pose)")
    rd.add_argument("--player-seed", type=int, default=1, help="with --control: the player's seed (default 1: not "
                                                                "`control record`'s default 0)")
    rd.add_argument("--joints", default=None, help="with --control: HIPS,LEFT_HIP,RIGHT_HIP,LEFT_FOOT,RIGHT_FOOT "
                                                   "(default LaFAN1's)")
    rd.add_argument("--search-every", type=int, default=10, help="with --control: frames between searches (default 10)")
    rd.add_argument("--anchor-halflife", type=float, default=1.0, metavar="S",
                    help="with --control: the controller is pulled onto the character, its gap in place and heading "
                         "halving every S seconds (default 1; 0: not, and the two drift apart)")
    _add_world_args(rd, "the run's own")
    rd.set_defaults(fn=cmd_render)

    vw = sub.add_parser("view", help="a web page with the policy tracking a clip live, the mocap as a ghost")
    vw.add_argument("run", help="run folder")
    vw.add_argument("--data", default=None, help="data spec to track (default: the run's own)")
    vw.add_argument("--clip", default=None, help="clip to start on (default: the first; the page picks others)")
    vw.add_argument("--checkpoint", default=None, help="best, or a snapshot of the run (default: the last)")
    vw.add_argument("--port", type=int, default=8080, help="port of the page (default 8080)")
    vw.add_argument("--host", default="0.0.0.0", help="address to serve on (default 0.0.0.0: every interface)")
    vw.add_argument("--seconds", type=float, default=None, help="stop after this long (default: at Ctrl-C)")
    _add_ghost_arg(vw)
    vw.add_argument("--control", default=None, metavar="SPEC",
                    help="steer a motion-matching controller on this locomotion database (a data spec of BVH takes on "
                         "the run's skeleton) from the page; the character tracks its output live")
    vw.add_argument("--joints", default=None, help="with --control: HIPS,LEFT_HIP,RIGHT_HIP,LEFT_FOOT,RIGHT_FOOT "
                                                   "(default LaFAN1's)")
    vw.add_argument("--search-every", type=int, default=10, help="with --control: frames between searches (default 10)")
    vw.add_argument("--anchor-halflife", type=float, default=1.0, metavar="S",
                    help="with --control: the controller is pulled onto the character, its gap in place and heading "
                         "halving every S seconds (default 1; 0: not, and the two drift apart)")
    _add_world_args(vw, "the run's own")
    vw.set_defaults(fn=cmd_view)

    rw = sub.add_parser("render-world-model", help="the world model's open-loop prediction beside the simulation")
    rw.add_argument("run", help="run folder")
    rw.add_argument("--out", required=True, help="FILE.png (four moments), .mp4 or .gif")
    rw.add_argument("--frames", type=int, default=32, help="frames the world model predicts open loop (default 32)")
    rw.set_defaults(fn=cmd_render_world_model)

    bw = bench.add_parser("world-model", help="open-loop world-model error against constant velocity")
    bw.add_argument("run", help="run folder")
    bw.add_argument("--windows", type=int, default=512, help="rollout windows (default 512)")
    bw.add_argument("--json", action="store_true", help="print a JSON object as the last line")
    bw.set_defaults(fn=cmd_bench_world_model)

    bn = bench.add_parser("control", help="the motion-matching controller: search time (against a naive search) "
                                           "and how closely it follows a scripted player")
    bn.add_argument("--data", required=True, help="the locomotion database (a data spec of BVH takes)")
    bn.add_argument("--seconds", type=float, default=120.0, help="seconds the player drives it (default 120)")
    bn.add_argument("--seed", type=int, default=0, help="the player's seed (default 0)")
    bn.add_argument("--search-every", type=int, default=10, help="frames between searches (default 10)")
    bn.add_argument("--settle", type=float, default=1.0, metavar="S",
                    help="follow errors over frames this long after the stick last changed (default 1 s)")
    bn.add_argument("--joints", default=None, help="HIPS,LEFT_HIP,RIGHT_HIP,LEFT_FOOT,RIGHT_FOOT (default LaFAN1's)")
    bn.add_argument("--json", action="store_true", help="print a JSON object as the last line")
    bn.set_defaults(fn=cmd_bench_control)

    bs = bench.add_parser("steer", help="how closely a run's character follows a steered motion-matching controller, "
                                         "and the player, with and without the anchor")
    bs.add_argument("run", help="run folder (a policy trained on a `control record` recording of the database)")
    bs.add_argument("--control", required=True, metavar="SPEC", help="the locomotion database (BVH takes on the "
                                                                     "run's skeleton)")
    bs.add_argument("--seconds", type=float, default=60.0, help="seconds the player steers each arm (default 60)")
    bs.add_argument("--player-seed", type=int, default=1,
                    help="the player's seed (default 1: not `control record`'s 0)")
    bs.add_argument("--anchor-halflife", default="1", metavar="S[,S...]",
                    help="anchor half-lives to measure beside no anchor, seconds (default 1)")
    bs.add_argument("--settle", type=float, default=1.0, metavar="S",
                    help="follow errors over frames this long after the stick last changed (default 1 s)")
    bs.add_argument("--search-every", type=int, default=10, help="frames between searches (default 10)")
    bs.add_argument("--joints", default=None, help="HIPS,LEFT_HIP,RIGHT_HIP,LEFT_FOOT,RIGHT_FOOT (default LaFAN1's)")
    bs.add_argument("--json", action="store_true", help="print a JSON object as the last line")
    bs.set_defaults(fn=cmd_bench_steer)

    bi = bench.add_parser("identical", help="whether runs' checkpoints hold the same networks and optimiser states, "
                                            "to the bit (a before/after of a change in minutes)")
    bi.add_argument("runs", nargs="+", help="run folders (or checkpoint files); each is compared with the first")
    bi.add_argument("--json", action="store_true", help="print a JSON object as the last line")
    bi.set_defaults(fn=cmd_bench_identical)

    bt = bench.add_parser("train-step", help="steps/s of a preset's world-model and policy steps, the gym's samples/s")
    bt.add_argument("--preset", default="paper", choices=["cpu", "paper"], help="training preset (default paper)")
    bt.add_argument("--data", default=None, help="data spec (default: a synthetic motion, no data or network needed)")
    bt.add_argument("--steps", type=int, default=20, help="timed steps of each network (default 20)")
    bt.add_argument("--gym-seconds", type=float, default=20.0, help="seconds the gym is timed (default 20)")
    bt.add_argument("--threads", type=int, default=None, help="gym threads (default: every core)")
    bt.add_argument("--set", action="append", metavar="KEY=VALUE", help="a training setting (repeatable)")
    bt.add_argument("--json", action="store_true", help="print a JSON object as the last line")
    bt.set_defaults(fn=cmd_bench_train_step)

    bg = bench.add_parser("gatherers", help="iterations/s and samples/s with the gym in-process and in Ray gatherers")
    bg.add_argument("--data", default=DEFAULT_DATA, help=f"data spec (default {DEFAULT_DATA})")
    bg.add_argument("--counts", default=None, help="gatherers of each run, comma-separated (default 0,1,2; 0: "
                                                   "in-process; the first is the baseline)")
    bg.add_argument("--minutes", type=float, default=5.0, help="training time of each run (default 5)")
    bg.add_argument("--warmup-s", type=float, default=150.0,
                    help="seconds of each run left out of its rates: compiles, Ray start, first fill (default 150)")
    bg.add_argument("--seed", type=int, default=0, help="seed of every run (default 0)")
    bg.add_argument("--set", action="append", metavar="KEY=VALUE", help="a training setting of every run (repeatable)")
    bg.add_argument("--out", default=None, help="folder (default runs/gatherers_<data>)")
    bg.add_argument("--json", action="store_true", help="print a JSON object as the last line")
    bg.set_defaults(fn=cmd_bench_gatherers)

    bp = bench.add_parser("push", help="the largest push a policy survives (DeepMimic's protocol)")
    bp.add_argument("run", help="run folder")
    bp.add_argument("--forces", default=None,
                    help="push sizes in newtons, comma-separated (default 0,100,200,300,400,600,800,1200)")
    bp.add_argument("--duration", type=float, default=0.2, help="seconds each push lasts (default 0.2)")
    bp.add_argument("--episodes", type=int, default=32, help="characters per size (default 32)")
    bp.add_argument("--checkpoint", default=None, help="networks to load (default: the run's last checkpoint)")
    bp.add_argument("--json", action="store_true", help="print a JSON object as the last line")
    bp.set_defaults(fn=cmd_bench_push)

    bb = bench.add_parser("boxes", help="normalised episode length against the mass of boxes thrown at the character "
                                        "(paper Fig. 13)")
    bb.add_argument("runs", nargs="+", help="run folders (SuperTrack's or PPO's), one line each in boxes.png")
    bb.add_argument("--masses", default=None, help="box masses in kg, comma-separated, lightest first (default "
                                                  "0,1,2,5,10,20)")
    bb.add_argument("--episodes", type=int, default=32, help="characters per mass (default 32)")
    bb.add_argument("--max-seconds", type=float, default=10.0, help="length of each episode (default 10)")
    bb.add_argument("--out", default="runs/bench_boxes", help="folder for boxes.json and boxes.png "
                                                             "(default runs/bench_boxes)")
    bb.add_argument("--json", action="store_true", help="print a JSON object as the last line")
    bb.set_defaults(fn=cmd_bench_boxes)

    demo = sub.add_parser("demo", help="the main job on the default dataset: train briefly, then evaluate")
    demo.add_argument("--data", default=DEFAULT_DATA, help=f"data spec (default {DEFAULT_DATA})")
    demo.add_argument("--minutes", type=float, default=10.5,
                      help="minutes from the demo's start to the end of its training: the data's first fetch and "
                           "the compile come out of them (default 10.5; the evaluations and the video take "
                           "about a minute more)")
    demo.add_argument("--out", default="runs/demo", help="run folder (default runs/demo)")
    demo.set_defaults(fn=cmd_demo)

    _add_export_parsers(sub, bench)
    _add_baseline_parsers(sub, bench)
    _add_learning_parser(bench)
    _add_experiment_parser(sub)
    ctl = sub.add_parser("control", help="motion matching: a kinematic controller that a player steers").add_subparsers(
        dest="what", required=True)
    rec = ctl.add_parser("record", help="a scripted random player drives the controller; the motion as a BVH that "
                                        "train takes")
    rec.add_argument("--data", required=True, help="the locomotion database (a data spec of BVH takes)")
    rec.add_argument("--minutes", type=float, default=15.0, help="length of the recording (default 15)")
    rec.add_argument("--out", required=True, help="FILE.bvh")
    rec.add_argument("--seed", type=int, default=0, help="the player's seed (default 0)")
    rec.add_argument("--search-every", type=int, default=10, help="frames between searches (default 10)")
    rec.add_argument("--joints", default=None, help="HIPS,LEFT_HIP,RIGHT_HIP,LEFT_FOOT,RIGHT_FOOT of the skeleton "
                                                     "(default LaFAN1's: Hips,LeftUpLeg,RightUpLeg,LeftFoot,RightFoot)")
    rec.set_defaults(fn=cmd_control_record)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    fn: Callable[[argparse.Namespace], None] = args.fn
    try:
        fn(args)
    except SupertrackError as e:
        print(f"supertrack: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("supertrack: interrupted", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
