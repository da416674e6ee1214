"""Weight averaging of checkpoints of one network: snapshot averaging and interpolation.

Two uses, one operation (a convex combination of parameter tensors, ``sum_k w_k theta_k`` with
``sum_k w_k = 1``):

- **snapshot averaging** of the kept checkpoints of one run (``--keep-every``): with batch-1
  clips whose loss spans three orders of magnitude, the iterates of a fine-tune random-walk around
  the minimum, and their mean is closer to it than any one of them (Polyak & Juditsky 1992;
  stochastic weight averaging, Izmailov et al. 2018, averages the snapshots of a cyclic or
  constant learning rate in the same way);
- **interpolation** between the weights a fine-tune started from and its result
  (``theta = (1 - l) theta_0 + l theta_1``; WiSE-FT, Wortsman et al. 2022): a fine-tune whose
  every iterate scores below its starting point on the selection set may still move the weights
  in a direction that helps, by less than its noise costs.

Both need the checkpoints to hold one network (the same :class:`~fovden.model.NetworkConfig`), and
are meaningful only within one basin: a fine-tune and its starting weights, or snapshots of one
run; averaging two independently trained networks gives nonsense (their channels are permuted
copies of each other). Used by ``scripts/average_weights.py``.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Sequence

import torch

from ..errors import CheckpointError, FovdenError
from ..model import MultiScaleDenoiser
from ..model.network import load_checkpoint, save_checkpoint


def parse_source(spec: str) -> tuple[str, float]:
    """``PATH`` or ``PATH:WEIGHT`` (weight 1 when absent) -> ``(path, weight)``."""
    path, sep, weight = spec.rpartition(":")
    if not sep or not path or os.path.exists(spec):   # no weight given (or a ':' inside the path)
        return spec, 1.0
    try:
        w = float(weight)
    except ValueError:
        raise FovdenError(f"'{spec}': give a source as PATH or PATH:WEIGHT, WEIGHT a number") from None
    return path, w


def average_checkpoints(sources: Sequence[tuple[str | os.PathLike, float]]) -> tuple[MultiScaleDenoiser, dict]:
    """The convex combination of the checkpoints' parameters, weights normalised to sum 1.

    Args:
        sources: ``(path, weight)`` pairs, weights > 0 (relative: they are divided by their sum).

    Returns:
        ``(model, meta)``: the averaged network (eval mode, CPU) and a record of what it was made
        of (``meta["averaged_from"]``: every source's path, weight and its own step / name).

    Raises:
        FovdenError / CheckpointError: no source, a weight <= 0, an unreadable checkpoint, or
        checkpoints of different networks (the message names the file).
    """
    if not sources:
        raise FovdenError("averaging needs at least one checkpoint")
    bad = [(str(p), w) for p, w in sources if not (w > 0)]
    if bad:
        raise FovdenError(f"every weight must be > 0: {bad}")
    total = float(sum(w for _, w in sources))
    first_path = str(sources[0][0])
    model, payload = load_checkpoint(first_path)
    config = model.config.to_dict()
    acc = {k: v.double() * (sources[0][1] / total) for k, v in model.state_dict().items()}
    record = [_source_record(first_path, sources[0][1] / total, payload)]
    for path, w in sources[1:]:
        other, other_payload = load_checkpoint(path)
        if other.config.to_dict() != config:
            diff = sorted(k for k, v in other.config.to_dict().items() if config.get(k) != v)
            raise CheckpointError(f"{path}: another network than {first_path} (config differs in {', '.join(diff)}); "
                                  "only checkpoints of one network can be averaged")
        for k, v in other.state_dict().items():
            acc[k] += v.double() * (w / total)
        record.append(_source_record(str(path), w / total, other_payload))
    state = model.state_dict()
    model.load_state_dict({k: acc[k].to(state[k].dtype) for k in state})
    return model.eval(), {"averaged_from": record}


def _source_record(path: str, weight: float, payload: dict) -> dict:
    meta = payload.get("meta", {}) or {}
    return {"path": path, "weight": round(weight, 6), "step": payload.get("step", meta.get("step"))}


def write_average(sources: Sequence[tuple[str | os.PathLike, float]], out: str | os.PathLike,
                  note: str | None = None) -> Path:
    """:func:`average_checkpoints` written to ``out`` (weights + config + meta, as shipped weights
    are; ``out`` must not be one of the sources: inputs are never overwritten)."""
    out = Path(out)
    if any(Path(p).resolve() == out.resolve() for p, _ in sources):
        raise FovdenError(f"{out}: the output is one of the sources; write the average to a new file")
    model, meta = average_checkpoints(sources)
    if note:
        meta["note"] = note
    save_checkpoint(out, model, meta=meta)
    return out


__all__ = ["average_checkpoints", "parse_source", "write_average"]
