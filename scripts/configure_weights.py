#!/usr/bin/env python
"""Write a copy of a checkpoint with weight-free NetworkConfig fields changed (no training).

    # kernel-real-v13: kernel-real-v12's weights with the band shrinkage switched on
    .venv/bin/python scripts/configure_weights.py weights-wip/kernel-real-v12.pt --out weights-wip/kernel-real-v13.pt \\
        --set shrink_detail=2 --set shrink_coarse=4 --name kernel-real-v13

Only the fields that change what is computed around the weights, not the weights' shapes, can be
set (:data:`SETTABLE`): the input exposure's key, the band shrinkage's lambdas (``shrink_box`` the
one towards the box mean: session 17's candidate is kernel-real-v13 with ``--set shrink_box=32``) and the
energy renormalisation's windows and bound, the accumulated input's ``accumulate_alpha_min`` and the
geometry-aware coarse term ``coarse_geometry`` (true / false: kernel-real-v15 is kernel-real-v14 with
``--set coarse_geometry=true``) and the foveated composite's geometry-aware steps ``composite_geometry``
(0-3) and its escaped-pixel rule ``composite_escaped_input`` (true / false), and ``escaped_input``, that rule in
the full output too (true / false), and the compositor's support gain ``coarse_support`` (its exponent, 0 off:
kernel-real-v18 is kernel-real-v17 with ``--set coarse_support=0.25``; it creates light at 1920x1080), and ``blank_input`` (true / false: a
blank-albedo pixel is its accumulated input). The output keeps
the source's weights and meta record, adds ``meta["configured_from"]`` (the source and the changes)
and ``meta["name"]``, and never overwrites its source.
"""

import argparse
import dataclasses
import sys
from pathlib import Path

from fovden.errors import FovdenError
from fovden.model.network import MultiScaleDenoiser, NetworkConfig, load_checkpoint, save_checkpoint

#: NetworkConfig fields that need no retraining to change (they do not change the state dict).
SETTABLE = ("exposure_key", "shrink_detail", "shrink_coarse", "shrink_box", "energy_window",
            "energy_window_coarsest", "energy_ratio_max", "accumulate_alpha_min", "coarse_geometry",
            "composite_geometry", "composite_escaped_input", "escaped_input",
            "coarse_support", "blank_input")
#: Of those, the integer ones (odd window sizes, the composite's number of geometry-aware steps).
INTEGER = ("energy_window", "energy_window_coarsest", "composite_geometry")
#: Of those, the switches (``true`` / ``false``, also ``1`` / ``0``).
BOOLEAN = ("coarse_geometry", "composite_escaped_input", "escaped_input", "blank_input")
BOOLEAN_VALUES = {"true": True, "1": True, "false": False, "0": False}


def parse_assignment(text: str) -> tuple[str, float | int | bool]:
    """``"name=value"`` -> (name, value: int for :data:`INTEGER`, bool for :data:`BOOLEAN`, else float);
    FovdenError for another field or a bad value."""
    name, sep, value = text.partition("=")
    if not sep or name not in SETTABLE:
        raise FovdenError(f"--set {text!r}: expected NAME=VALUE with NAME one of {', '.join(SETTABLE)}")
    if name in BOOLEAN:
        if value.lower() not in BOOLEAN_VALUES:
            raise FovdenError(f"--set {text!r}: {value!r} is not true or false")
        return name, BOOLEAN_VALUES[value.lower()]
    try:
        return name, int(value) if name in INTEGER else float(value)
    except ValueError:
        kind = "an integer" if name in INTEGER else "a number"
        raise FovdenError(f"--set {text!r}: {value!r} is not {kind}") from None


def configure(source: str, out: str, changes: dict[str, float | int | bool], name: str | None) -> Path:
    """Write ``source``'s weights with ``changes`` applied to its config to ``out``; returns ``out``."""
    if Path(out).resolve() == Path(source).resolve():
        raise FovdenError(f"{out}: the output would overwrite its source; give another --out")
    model, payload = load_checkpoint(source)
    config = dataclasses.replace(model.config, **changes)     # validated by NetworkConfig.__post_init__
    new = MultiScaleDenoiser(NetworkConfig.from_dict(config.to_dict()))
    new.load_state_dict(model.state_dict(), strict=True)
    meta = dict(payload.get("meta") or {})
    meta["configured_from"] = {"source": str(source), "changes": dict(changes)}
    if name:
        meta["name"] = name
    save_checkpoint(out, new, meta)
    return Path(out)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("source", help="the checkpoint to copy")
    parser.add_argument("--out", required=True, help="the weights file to write")
    parser.add_argument("--set", action="append", default=[], metavar="NAME=VALUE", dest="changes",
                        help=f"a field to change, one of {', '.join(SETTABLE)} (repeatable)")
    parser.add_argument("--name", default=None, help="the name recorded in the file's meta")
    args = parser.parse_args(argv)
    try:
        changes = dict(parse_assignment(c) for c in args.changes)
        if not changes:
            raise FovdenError("nothing to change: give at least one --set NAME=VALUE")
        out = configure(args.source, args.out, changes, args.name)
    except FovdenError as e:   # CheckpointError is one
        print(f"configure_weights.py: {e}", file=sys.stderr)
        return 2
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
