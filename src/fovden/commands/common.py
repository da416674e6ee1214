"""Options and helpers shared by every subcommand.

Conventions (issue #2):

* ``--gaze X,Y|center|corner``: continuous pixel coordinates, x right, y down, origin at the
  top-left corner of pixel (0, 0), so pixel (i, j)'s centre is (i + 0.5, j + 0.5).
  ``center`` is (W/2, H/2), ``corner`` is (0, 0).
* ``--json [FILE]``: JSON to FILE, or to standard output when no FILE is given.
* ``--device cpu|cuda``.
* ``--display SPEC``: the display the frames fill the width of, which sets the foveation radii:
  a preset (``paper``), ``WIDTH_CM,DISTANCE_CM[,WIDTH_PX[xHEIGHT_PX]]`` or
  ``hmd:FOV_X_DEG,WIDTH_PX[xHEIGHT_PX]`` (:func:`fovden.foveation.parse_display`).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from typing import Any

from ..errors import FovdenError


class GazeSpec:
    """A parsed ``--gaze`` value; resolve it against a frame size with :meth:`resolve`."""

    def __init__(self, text: str):
        self.text = text.strip().lower()
        self.xy: tuple[float, float] | None = None
        if self.text not in ("center", "centre", "corner"):
            parts = self.text.split(",")
            try:
                x, y = (float(p) for p in parts)
            except ValueError:
                raise argparse.ArgumentTypeError(
                    f"invalid gaze {text!r}: expected X,Y in pixels, 'center' or 'corner'"
                ) from None
            if not (math.isfinite(x) and math.isfinite(y)):
                raise argparse.ArgumentTypeError(f"invalid gaze {text!r}: coordinates must be finite")
            self.xy = (x, y)

    def resolve(self, width: int, height: int) -> tuple[float, float]:
        """Gaze in continuous pixel coordinates of a ``width`` x ``height`` frame."""
        if self.xy is not None:
            return self.xy
        if self.text == "corner":
            return (0.0, 0.0)
        return (width / 2.0, height / 2.0)

    def __repr__(self) -> str:  # pragma: no cover - debugging aid
        return f"GazeSpec({self.text!r})"


def add_gaze(parser: argparse.ArgumentParser, default: str | None = "center") -> None:
    """Add ``--gaze X,Y|center|corner``."""
    parser.add_argument(
        "--gaze", type=GazeSpec, default=GazeSpec(default) if default else None, metavar="X,Y|center|corner",
        help="gaze point in pixels (pixel (i,j)'s centre is (i+0.5, j+0.5)), 'center' = (W/2,H/2) "
        "or 'corner' = (0,0)" + (f" (default: {default})" if default else ""),
    )


def add_json(parser: argparse.ArgumentParser) -> None:
    """Add ``--json [FILE]`` (no FILE: standard output)."""
    parser.add_argument(
        "--json", nargs="?", const="-", default=None, metavar="FILE",
        help="write the results as JSON to FILE, or to standard output without FILE",
    )


def add_device(parser: argparse.ArgumentParser) -> None:
    """Add ``--device cpu|cuda`` (default: cuda when available, else cpu)."""
    parser.add_argument("--device", choices=("cpu", "cuda"), default=None,
                        help="compute device (default: cuda if available, else cpu)")


def add_display(parser: argparse.ArgumentParser) -> None:
    """Add ``--display SPEC`` (default ``paper``); :func:`resolve_display` parses it."""
    parser.add_argument(
        "--display", default="paper", metavar="SPEC",
        help="the display the frames fill the width of, which sets the layer radii: a preset (paper = 51 cm "
        "wide at 59 cm, 1920x1080, Guenther et al. 2012), WIDTH_CM,DISTANCE_CM[,WIDTH_PX[xHEIGHT_PX]] "
        "(default resolution 1920x1080, height 9/16 of the width) or hmd:FOV_X_DEG,WIDTH_PX[xHEIGHT_PX] "
        "(per-eye horizontal field of view and resolution; lens distortion ignored) (default: paper)",
    )


def resolve_display(spec: str | None):
    """The :class:`fovden.foveation.Display` of a ``--display`` value (one-line FovdenError if bad)."""
    from ..foveation import parse_display

    return parse_display(spec)


def log_display(display, spec: str | None, frame_sizes, n_layers: int, log=print) -> dict:
    """Print the display and the layer radii it gives (one line); return that summary for the JSON."""
    from ..foveation import display_layout, format_display_layout

    summary = display_layout(display, frame_sizes, n_layers)
    summary["spec"] = spec
    log(format_display_layout(summary, spec))
    return summary


def add_halo(parser: argparse.ArgumentParser) -> None:
    """Add ``--halo PX``: context computed around each finer layer's exact box."""
    parser.add_argument("--halo", type=int, default=None, metavar="PX",
                        help="context pixels (at each layer's resolution) computed around layers 1-3's "
                             "regions; default 0 (the paper's layout); 32, the network's receptive radius, "
                             "makes foveated equal the full run inside every region (BENCHMARKS.md "
                             "measures the difference: relMSE 2e-10 at 1080p)")


def add_backend(parser: argparse.ArgumentParser, several: bool = False) -> None:
    """Add ``--backend``: what runs the UNets (:mod:`fovden.runtimes`); ``several``: a comma list."""
    from ..runtimes import RUNTIMES

    names = "|".join(RUNTIMES)
    if several:
        parser.add_argument("--backend", type=_runtime_list, default=("torch",), metavar="LIST",
                            help=f"what runs the UNets, a comma list of {names} (default torch); the first "
                                 "is judged against the targets, each further one is timed beside it "
                                 "(modes named full@RUNTIME, ...)")
    else:
        parser.add_argument("--backend", choices=RUNTIMES, default="torch",
                            help="what runs the UNets: PyTorch (default), ONNX Runtime, or OpenVINO in float32 / "
                                 "bfloat16 (CPU; the graphs are exported once per network and cached; docs/onnx.md)")


def _runtime_list(text: str) -> tuple[str, ...]:
    from ..runtimes import RUNTIMES

    names = tuple(t.strip() for t in text.split(",") if t.strip())
    bad = [n for n in names if n not in RUNTIMES]
    if not names or bad or len(set(names)) != len(names):
        raise argparse.ArgumentTypeError(f"{text!r}: a comma list of distinct names from {', '.join(RUNTIMES)}")
    return names


def add_history(parser: argparse.ArgumentParser) -> None:
    """Add ``--fp32-history``: keep the temporal history in float32 instead of float16."""
    parser.add_argument("--fp32-history", action="store_true",
                        help="keep the temporal history (previous output, depth, normal) in float32, the "
                             "training path's precision, instead of float16 (half the memory traffic; "
                             "BENCHMARKS.md measures the difference)")


def resolve_device(name: str | None):
    """Turn a ``--device`` value into a ``torch.device``, with a clear error for missing CUDA."""
    import torch

    if name is None:
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda" and not torch.cuda.is_available():
        raise FovdenError("--device cuda was asked for but this PyTorch build sees no CUDA GPU; use --device cpu")
    return torch.device(name)


def write_json(target: str | None, payload: Any) -> None:
    """Write ``payload`` as indented JSON to ``target`` ('-' = stdout; None = do nothing).

    Files are written atomically (temporary name, then rename).
    """
    if target is None:
        return
    text = json.dumps(payload, indent=2, sort_keys=False, default=_json_default) + "\n"
    if target == "-":
        sys.stdout.write(text)
        return
    directory = os.path.dirname(os.path.abspath(target))
    os.makedirs(directory, exist_ok=True)
    tmp = f"{target}.tmp{os.getpid()}"
    with open(tmp, "w") as f:
        f.write(text)
    os.replace(tmp, target)


def _json_default(obj: Any) -> Any:
    """JSON encoder for numpy scalars/arrays and tuples-of-numbers."""
    try:
        import numpy as np

        if isinstance(obj, np.generic):
            return obj.item()
        if isinstance(obj, np.ndarray):
            return obj.tolist()
    except ImportError:  # pragma: no cover
        pass
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")
