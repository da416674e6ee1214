#!/usr/bin/env python
"""Export a training checkpoint to the shipped weights and write their training record.

Usage (from the repository root)::

    .venv/bin/python scripts/validate_weights.py --export-from /work/runs/default/checkpoint.pt \
        --weights src/fovden/weights/default.pt --val /work/data/val --run /work/runs/default \
        --train-data /work/data/train --record src/fovden/weights/TRAINING.md --threads 2

Everything is done by :func:`fovden.train.validate.main` (see its ``--help``).
"""

import sys

from fovden.train.validate import main

if __name__ == "__main__":
    sys.exit(main())
