"""The ``fovden`` command line: parses arguments and calls library functions.

Each subcommand lives in ``fovden.commands.<name>`` and exposes

* ``HELP``: a one-line description,
* ``add_arguments(parser)``: adds its options,
* ``run(args) -> int``: does the work and returns the exit status.

Errors derived from :class:`fovden.errors.FovdenError` (and a few expected OS errors)
become one line ``fovden <cmd>: error: ...`` on standard error with exit status 2; a
traceback is shown only for real bugs, or for everything with ``FOVDEN_DEBUG=1``.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

from .errors import FovdenError

#: Subcommand name -> module under ``fovden.commands`` (the order is the help's order).
COMMANDS = {
    "info": "info",
    "foveation": "foveation",
    "render": "render",
    "import": "import_",
    "train": "train",
    "denoise": "denoise",
    "demo": "demo",
    "eval": "evaluate",
    "bench": "bench",
    "view": "view",
    "gaze": "gaze",
    "export": "export",
}


def build_parser() -> argparse.ArgumentParser:
    """Build the top-level parser with one sub-parser per available subcommand."""
    from . import __version__

    parser = argparse.ArgumentParser(
        prog="fovden",
        description="Foveated Monte-Carlo denoising (Milef & Kalantari 2021).",
    )
    parser.add_argument("--version", action="version", version=f"fovden {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name, module_name in COMMANDS.items():
        try:
            module = importlib.import_module(f"fovden.commands.{module_name}")
        except ModuleNotFoundError as exc:  # a subcommand whose optional module is absent
            if exc.name != f"fovden.commands.{module_name}":
                raise
            continue
        p = sub.add_parser(name, help=module.HELP, description=module.HELP)
        module.add_arguments(p)
        p.set_defaults(_run=module.run, _name=name)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``fovden`` console script; returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    debug = os.environ.get("FOVDEN_DEBUG") == "1"
    from .runtime import keep_freed_memory
    keep_freed_memory()   # large per-frame tensors are reused instead of re-faulted (see fovden.runtime)
    try:
        return int(args._run(args) or 0)
    except FovdenError as exc:
        if debug:
            raise
        print(f"fovden {args._name}: error: {exc}", file=sys.stderr)
        return 2
    except (FileNotFoundError, PermissionError, IsADirectoryError, NotADirectoryError) as exc:
        if debug:
            raise
        print(f"fovden {args._name}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"fovden {args._name}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
