"""Choosing weights on the selection set: the rule every choice of issue 12 follows.

The selection set is the sequences no report is made on (``scripts/render_real.sh``: dining-room
and staircase2 at 384x216, and the same two at 1920x1080, ``selection-1080``). Each candidate is
measured with ``fovden eval ... --json`` on every selection sequence; the rule, written down in
BENCHMARKS.md ("Issue 12") after kernel-real-v7 won at 384x216 and lost at the display size:

1. the mean FovVideoVDP JOD of the **full** output over all selection sequences, both sizes,
   higher first (values within :data:`JOD_TIE` of the best count as a tie);
2. among tied candidates, the mean relMSE of the full output, lower first;
3. the light bounds are checked, not ranked: a candidate whose worst full-output peak ratio
   is more than :data:`PEAK_MARGIN` times the worst of the other candidates' is flagged
   (kernel-real-v7's 7.16 against v6's 1.76 at 1920x1080), and so is one whose sequence energy
   ratio leaves the bound where the others' stays inside.

A sequence is keyed by (scene, width x height, exposure), so one scene at two sizes, or measured
at ``fovden eval --exposure 0.125`` and ``--exposure 8`` as well (the key gains `` x0.125``), counts
once per key; every candidate must have been measured on the same keys.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable

from ..errors import FovdenError
from ..metrics import ENERGY_RATIO_RANGE

#: mean JOD differences below this are a tie (the tables print two decimals)
JOD_TIE = 0.005
#: a worst peak ratio this many times the other candidates' worst is flagged
PEAK_MARGIN = 2.0


@dataclass
class SequenceFigures:
    """One selection sequence's full-output figures of one candidate."""

    key: str            # "scene WxH"
    jod: float
    relmse: float
    peak: float
    energy: float


@dataclass
class Candidate:
    """A candidate's figures over the selection set and its place by the rule."""

    name: str
    sequences: dict[str, SequenceFigures] = field(default_factory=dict)
    rank: int = 0
    flags: list[str] = field(default_factory=list)

    @property
    def mean_jod(self) -> float:
        return sum(s.jod for s in self.sequences.values()) / len(self.sequences)

    @property
    def mean_relmse(self) -> float:
        return sum(s.relmse for s in self.sequences.values()) / len(self.sequences)

    @property
    def worst_peak(self) -> float:
        return max(s.peak for s in self.sequences.values())


def _get(d: dict, *path: str, where: str) -> float:
    for p in path:
        if not isinstance(d, dict) or p not in d:
            raise FovdenError(f"{where}: no '{'.'.join(path)}' (was it written by `fovden eval --json` "
                              "with FovVideoVDP on?)")
        d = d[p]
    value = float(d) if d is not None else math.nan
    if not math.isfinite(value):
        raise FovdenError(f"{where}: '{'.'.join(path)}' is not a number ({d!r}); re-run `fovden eval` with FovVideoVDP")
    return value


def sequence_key(s: dict) -> str:
    """``"scene WxH"`` of one ``fovden eval --json`` sequence entry, ``"scene WxH x8"`` when it was
    measured at ``--exposure 8`` (files without an ``exposure`` field were measured at 1)."""
    key = f"{s.get('scene', Path(str(s.get('path', '?'))).name)} {s.get('width')}x{s.get('height')}"
    exposure = float(s.get("exposure", 1.0) or 1.0)
    return key if exposure == 1.0 else f"{key} x{exposure:g}"


def read_eval(path: str | Path) -> list[SequenceFigures]:
    """The full-output figures of every sequence in one ``fovden eval --json`` file."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise FovdenError(f"{path}: cannot read an eval JSON ({e}); write one with `fovden eval SEQ.. --json FILE`") from None
    seqs = data.get("sequences") if isinstance(data, dict) else None
    if not seqs:
        raise FovdenError(f"{path}: no 'sequences' list; is it a `fovden eval --json` file?")
    out = []
    for s in seqs:
        where = f"{path} ({s.get('scene', '?')})"
        out.append(SequenceFigures(
            key=sequence_key(s),
            jod=_get(s, "metrics", "full", "fvvdp_jod", where=where),
            relmse=_get(s, "metrics", "full", "relmse", where=where),
            peak=_get(s, "light", "full", "peak_ratio", where=where),
            energy=_get(s, "light", "full", "energy_ratio", where=where)))
    return out


def gather(name: str, paths: Iterable[str | Path]) -> Candidate:
    """One candidate from its eval JSON files (a sequence measured twice is an error)."""
    cand = Candidate(name)
    for path in paths:
        for fig in read_eval(path):
            if fig.key in cand.sequences:
                raise FovdenError(f"{name}: sequence '{fig.key}' appears twice ({path}); give each once")
            cand.sequences[fig.key] = fig
    if not cand.sequences:
        raise FovdenError(f"{name}: no eval JSON given")
    return cand


def rank(candidates: list[Candidate]) -> list[Candidate]:
    """Order ``candidates`` by the rule of the module docstring; set ``rank`` and ``flags``."""
    if not candidates:
        raise FovdenError("no candidates to rank")
    keys = set(candidates[0].sequences)
    for c in candidates[1:]:
        if set(c.sequences) != keys:
            missing = sorted(keys ^ set(c.sequences))
            raise FovdenError(f"{c.name} and {candidates[0].name} were measured on different sequences "
                              f"({', '.join(missing)}): measure every candidate on the same selection set")
    best_jod = max(c.mean_jod for c in candidates)

    def key(c: Candidate) -> tuple[float, float]:
        jod = best_jod if best_jod - c.mean_jod < JOD_TIE else c.mean_jod   # tied with the best
        return -jod, c.mean_relmse
    ordered = sorted(candidates, key=key)
    for i, c in enumerate(ordered, 1):
        c.rank = i
        others = [o for o in candidates if o is not c]
        if others:
            worst_other = max(o.worst_peak for o in others)
            if c.worst_peak > PEAK_MARGIN * worst_other:
                c.flags.append(f"peak {c.worst_peak:.2f} > {PEAK_MARGIN:g}x the others' worst ({worst_other:.2f})")
            lo, hi = ENERGY_RATIO_RANGE
            for seq, s in c.sequences.items():
                inside = [lo <= o.sequences[seq].energy <= hi for o in others]
                if not lo <= s.energy <= hi and any(inside):
                    c.flags.append(f"energy {s.energy:.3f} outside {lo}-{hi} in {seq}, where another candidate is inside")
    return ordered


def table(ordered: list[Candidate]) -> str:
    """A Markdown table of the ranking: per-sequence full JOD, the means, worst peak, flags."""
    keys = sorted(ordered[0].sequences)
    head = "| rank | weights | " + " | ".join(f"JOD {k}" for k in keys) + \
        " | mean JOD | mean relMSE | worst peak | energy per sequence | flags |"
    lines = [head, "|" + "---|" * (7 + len(keys))]
    for c in ordered:
        lines.append(f"| {c.rank} | {c.name} | " + " | ".join(f"{c.sequences[k].jod:.3f}" for k in keys) +
                     f" | {c.mean_jod:.3f} | {c.mean_relmse:.4f} | {c.worst_peak:.2f} | " +
                     " / ".join(f"{c.sequences[k].energy:.3f}" for k in keys) +
                     f" | {'; '.join(c.flags) or '-'} |")
    return "\n".join(lines)
