#!/usr/bin/env python
"""Average checkpoints of one network: snapshot averaging or interpolation (fovden.train.averaging).

    # the mean of a run's kept snapshots (equal weights)
    .venv/bin/python scripts/average_weights.py --out avg.pt RUN/step200.pt RUN/step300.pt RUN/step400.pt
    # halfway between the weights a fine-tune started from and its result (WiSE-FT)
    .venv/bin/python scripts/average_weights.py --out mid.pt start.pt:0.5 RUN/step400.pt:0.5

Each source is PATH or PATH:WEIGHT (relative weights, > 0, normalised to sum 1). The output holds
weights + config + a record of its sources (meta["averaged_from"]); it never overwrites a source.
"""

import argparse
import sys

from fovden.errors import FovdenError
from fovden.train.averaging import parse_source, write_average


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("sources", nargs="+", metavar="PATH[:WEIGHT]", help="checkpoints of one network")
    parser.add_argument("--out", required=True, help="the averaged weights file to write")
    parser.add_argument("--note", default=None, help="a line recorded in the file's meta")
    args = parser.parse_args(argv)
    try:
        out = write_average([parse_source(s) for s in args.sources], args.out, args.note)
    except FovdenError as e:   # CheckpointError is one
        print(f"average_weights.py: {e}", file=sys.stderr)
        return 2
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
