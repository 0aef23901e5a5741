"""Options written after a data spec, each behind a ``#``:

- ``#exclude=TAG,TAG``: leave out the clips that carry any of these tags, in any case (see
  :func:`supertrack.mocap.database.clip_tags`: a clip's name, the words of its name with and without
  their digits, its folder and its kind), e.g. ``../shared/data/lafan1#exclude=ground,obstacles``;
- ``#seconds=A-B``: keep only seconds ``A`` to ``B`` of each clip the spec names (``A-`` to the end,
  ``-B`` from the start), e.g. ``lafan1/ground2_subject2.bvh#seconds=0-12.5``;
- ``#weight=W``: draw reference-state starts from this spec's clips ``W`` times as often per second
  of motion as from the others (the default draws every second of every clip alike); after
  ``deepmimic:``, ``NAME*W`` weighs one clip of the list, e.g. ``deepmimic:walk*10,run,jump``
  (a clip named twice keeps its first weight);
- ``#root-above=H``: keep only the stretches of each clip in which its root joint (the hips) stays at
  least ``H`` metres above the ground, less half a second at each end that borders a lower part (the
  way down and back up), and at least two seconds long (see
  :func:`supertrack.mocap.database.upright_stretches`): the parts a flat-ground character can follow,
  without lying on the floor or crawling, e.g. ``../shared/data/lafan1#root-above=0.5``; each stretch is
  a clip named ``name[A-Bs]`` with the take's tags, and a clip that never goes below ``H`` stays whole;
- ``#mirror``: each clip with left and right swapped, reflected across the world's x-z plane (see
  :mod:`supertrack.mocap.mirror`), named ``name[mirror]`` and tagged ``mirrored``: motion of the same
  skeleton that a policy trained on the plain clips never saw, e.g. ``../shared/data/lafan1#mirror``;
- ``#tag=NAME,NAME``: give this spec's clips these tags too (in lower case), for ``#exclude=`` and
  for the figures per tag of ``eval --per-clip``, e.g. ``deepmimic:walk,run#tag=locomotion``.

They may be given in any order: ``lafan1#exclude=ground#seconds=5-``. The options travel with the
spec string, so a run's ``config.yaml`` keeps them and every later command reads the same clips.
"""

from __future__ import annotations

import dataclasses
import math
import re
from dataclasses import dataclass

from supertrack.errors import SupertrackError

KEYS = ("exclude", "seconds", "weight", "tag", "mirror", "root-above")
_FLAGS = ("mirror",)  # options without a value
_SCHEME = "deepmimic:"
_WEIGHTED = re.compile(r"^(?P<name>[^*]+)\*(?P<weight>[^*]+)$")  # NAME*W in a deepmimic: list


@dataclass(frozen=True)
class SpecOptions:
    """What follows a spec's ``#``: tags to leave out, a span of seconds (``end`` None: to the end), a
    weight, and tags to add."""

    exclude: frozenset[str] = frozenset()
    start_s: float = 0.0
    end_s: float | None = None
    weight: float = 1.0  # of the starts drawn per second of these clips, against the others'
    tags: frozenset[str] = frozenset()
    mirror: bool = False  # left and right swapped, see supertrack.mocap.mirror
    root_above_m: float | None = None  # keep only the stretches with the root this high (None: all)

    @property
    def cut(self) -> bool:
        """Whether a span of seconds was asked for."""
        return self.start_s > 0.0 or self.end_s is not None


def split_spec(spec: str) -> tuple[str, SpecOptions]:
    """``(spec without its options, the options)``; SupertrackError naming the bad part otherwise."""
    base, *parts = spec.split("#")
    exclude: set[str] = set()
    tags: set[str] = set()
    span: tuple[float, float | None] = (0.0, None)
    weight = 1.0
    mirror = False
    root_above = None
    seen = set()
    for part in parts:
        key, eq, value = part.partition("=")
        key = key.strip().lower()
        if key in _FLAGS and eq:
            raise SupertrackError(f"data spec '{spec}': #{key} takes no value (write '#{key}', not '#{part}')")
        if key in KEYS and not eq and key not in _FLAGS:
            raise SupertrackError(f"data spec '{spec}': #{key} takes a value (#{key}=...)")
        if key not in KEYS:
            raise SupertrackError(f"data spec '{spec}': '#{part}' is not an option; known: "
                                  + ", ".join(f"#{k}" if k in _FLAGS else f"#{k}=..." for k in KEYS))
        if key in seen:
            raise SupertrackError(f"data spec '{spec}': #{key}{'' if key in _FLAGS else '='} is given twice")
        seen.add(key)
        if key in ("exclude", "tag"):
            named = {t.strip().lower() for t in value.split(",") if t.strip()}  # tags match in any case
            if not named:
                raise SupertrackError(f"data spec '{spec}': #{key}= names no tag")
            exclude, tags = (named, tags) if key == "exclude" else (exclude, named)
        elif key == "mirror":
            mirror = True
        elif key == "weight":
            weight = _weight(spec, f"#weight={value}", value)
        elif key == "root-above":
            root_above = _metres(spec, f"#root-above={value}", value)
        else:
            span = _seconds(spec, value)
    return base.strip(), SpecOptions(frozenset(exclude), *span, weight, frozenset(tags), mirror, root_above)


def split_weighted(spec: str) -> list[tuple[str, SpecOptions]]:
    """:func:`split_spec`, with a ``deepmimic:`` list that weighs some of its clips (``walk*10,run``)
    split into one spec per clip, each with its weight (times any ``#weight=``), in the list's order."""
    base, opts = split_spec(spec)
    if not base.lower().startswith(_SCHEME) or "*" not in base:
        return [(base, opts)]
    out = []
    for item in (n.strip() for n in base[len(_SCHEME):].split(",")):
        if not item:
            continue
        m = _WEIGHTED.match(item)
        name, weight = (m["name"].strip(), _weight(spec, item, m["weight"])) if m else (item, 1.0)
        if "*" in name:
            raise SupertrackError(f"data spec '{spec}': '{item}' is not NAME or NAME*WEIGHT")
        out.append((_SCHEME + name, dataclasses.replace(opts, weight=opts.weight * weight)))
    return out


def _weight(spec: str, part: str, value: str) -> float:
    return _positive(spec, part, value, "a weight")


def _metres(spec: str, part: str, value: str) -> float:
    return _positive(spec, part, value, "a height in metres")


def _positive(spec: str, part: str, value: str, what: str) -> float:
    """``value`` as a finite number above 0; SupertrackError saying it needs ``what`` otherwise."""
    try:
        x = float(value)
    except ValueError:
        x = float("nan")
    if not (math.isfinite(x) and x > 0):
        raise SupertrackError(f"data spec '{spec}': '{part}' needs {what} above 0, not '{value}'")
    return x


def _seconds(spec: str, value: str) -> tuple[float, float | None]:
    """``A-B`` / ``A-`` / ``-B`` as ``(start, end or None)``."""
    start, dash, end = value.strip().partition("-")
    try:
        if not dash:
            raise ValueError
        a = float(start) if start.strip() else 0.0
        b = float(end) if end.strip() else None
    except ValueError:
        raise SupertrackError(f"data spec '{spec}': #seconds= takes START-END in seconds (e.g. 0-12.5, 5-, -30), "
                              f"not '{value}'") from None
    if a < 0 or (b is not None and b <= a):
        raise SupertrackError(f"data spec '{spec}': #seconds={value} is empty or negative (needs 0 <= START < END)")
    return a, b
