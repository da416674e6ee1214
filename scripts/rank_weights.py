#!/usr/bin/env python3
"""Rank candidate weights on the selection set by issue 12's rule (fovden.train.selection).

    scripts/rank_weights.py v6=sel_v6.json,sel1080_dining_v6.json,sel1080_stair_v6.json \\
                            thin200=sel_thin200.json,sel1080_dining_t200.json,...

Each argument is NAME=JSON[,JSON..]: the `fovden eval --json` files of one candidate, together
covering every selection sequence (both sizes). Prints a Markdown table, best first.
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

from fovden.errors import FovdenError  # noqa: E402
from fovden.train.selection import gather, rank, table  # noqa: E402


def main(argv: list[str]) -> int:
    if not argv or any(a in ("-h", "--help") for a in argv):
        print(__doc__.strip())
        return 0 if argv else 2
    try:
        cands = []
        for arg in argv:
            name, sep, files = arg.partition("=")
            if not sep or not name or not files:
                raise FovdenError(f"'{arg}': give each candidate as NAME=EVAL.json[,EVAL.json..]")
            cands.append(gather(name, files.split(",")))
        print(table(rank(cands)))
    except FovdenError as e:
        print(f"rank_weights.py: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
