"""``supertrack``: the command line. Each subcommand is a short function over the library.

Bad input is reported as one line on stderr with exit status 2 (no traceback); commands that
measure something print one JSON object as their last line with ``--json``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Callable

from supertrack.errors import SupertrackError

DEFAULT_DATA = "deepmimic:walk"


def _print_json(obj: dict) -> None:
    print(json.dumps(obj), flush=True)


# -- data ------------------------------------------------------------------------------------
def cmd_data_inspect(args: argparse.Namespace) -> None:
    from supertrack.mocap.database import clip_summary, load_database

    db = load_database(args.paths, units=args.units)
    rows = [clip_summary(c) for c in db.clips]
    for r in rows:
        print(f"{r['clip']:<28} {r['frames_60hz']:>7} frames @60Hz  src {r['source_fps']:>7.3f} fps  "
              f"{r['duration_s']:>8.2f} s  {r['joints']:>3} joints  units {r['units']:<4} "
              f"{'cyclic' if r['cyclic'] else 'once':<6} height {r['height_m']:.2f} m")
    if args.json:
        _print_json({"clips": rows, "kind": db.kind, "total_frames_60hz": db.num_frames})


# -- shared set-up ---------------------------------------------------------------------------
def _setup_threads(threads: int | None) -> int:
    import torch

    threads = threads or os.cpu_count() or 1
    torch.set_num_threads(max(1, threads))
    return threads


def build_world(data: str | list[str], characters: int, threads: int, seed: int = 0,
                character: str = "auto", units: str | None = None, max_frames: int = 512):
    """Database, character, reference and gym for a data spec."""
    from supertrack.character.reference import build_reference
    from supertrack.character.registry import get_character
    from supertrack.mocap.database import load_database
    from supertrack.sim.gym import Gym, GymConfig

    db = load_database(data, units=units)
    char = get_character(character, db)
    ref = build_reference(db.clips, char, db.weights)
    gym = Gym(char, ref, GymConfig(characters=characters, threads=threads, seed=seed, max_frames=max_frames))
    return db, char, ref, gym


# -- bench -----------------------------------------------------------------------------------
def cmd_bench_gym(args: argparse.Namespace) -> None:
    from supertrack.bench.gym import bench_gym

    threads = args.threads or os.cpu_count() or 1
    _setup_threads(1)  # the gym's tensors are small: torch's own threads would only compete with MuJoCo's
    _, char, _, gym = build_world(args.data, args.characters, threads, character=args.character)
    print(f"bench gym: {char.name}, {args.characters} characters, {threads} threads, {args.seconds:.0f} s",
          flush=True)
    result = bench_gym(gym, args.seconds)
    print(f"gym {result['samples_per_s']:,.0f} samples/s, raw MuJoCo {result['raw_physics_samples_per_s']:,.0f}"
          f" samples/s, ratio {result['ratio']:.3f}, zero-policy normalised episode length "
          f"{result['normalized_episode_length']}")
    if args.json:
        _print_json(result)


# -- demo ------------------------------------------------------------------------------------
def cmd_demo(args: argparse.Namespace) -> None:
    from supertrack.bench.gym import bench_gym

    threads = _setup_threads(None)
    print(f"demo: data {args.data} (fetched on first use), zero policy in the gym for {args.seconds:.0f} s")
    _, char, _, gym = build_world(args.data, 64, threads)
    result = bench_gym(gym, args.seconds)
    print(f"{char.name}: {result['samples_per_s']:,.0f} samples/s; plain PD on the mocap survives "
          f"{result['normalized_episode_length']} of a 512-frame episode on average")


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

    bench = sub.add_parser("bench", help="benchmarks").add_subparsers(dest="bench_command", required=True)
    bg = bench.add_parser("gym", help="gym samples/s against raw MuJoCo stepping")
    bg.add_argument("--data", default=DEFAULT_DATA, help=f"data spec (default {DEFAULT_DATA})")
    bg.add_argument("--character", default="auto", help="character (default: by data)")
    bg.add_argument("--characters", type=int, default=256, help="characters in parallel (default 256)")
    bg.add_argument("--seconds", type=float, default=20.0, help="measuring time (default 20)")
    bg.add_argument("--threads", type=int, default=None, help="threads (default: all cores)")
    bg.add_argument("--json", action="store_true", help="print a JSON object as the last line")
    bg.set_defaults(fn=cmd_bench_gym)

    demo = sub.add_parser("demo", help="the main job on the default dataset")
    demo.add_argument("--data", default=DEFAULT_DATA, help=f"data spec (default {DEFAULT_DATA})")
    demo.add_argument("--seconds", type=float, default=10.0, help="gym time (default 10)")
    demo.set_defaults(fn=cmd_demo)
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
