"""The validation table of the shipped weights, and the training record ``weights/TRAINING.md``.

On every validation sequence (whole frames, the sequence's own spp, normally 1), for

* ``noisy``: the input ``color`` itself,
* ``ours``: the network, full resolution, recurrent (:func:`fovden.train.unroll.denoise_step`),
* ``oidn``: Intel Open Image Denoise, quality "high", albedo + normal, ``cleanAux`` (our
  auxiliary buffers are noise-free; :class:`fovden.baselines.oidn.OIDNDenoiser`),

it reports relMSE (linear HDR), PSNR and SSIM (on :func:`fovden.tonemap.tonemap` output), all
averaged over frames and then sequences, and the temporal error
(:func:`fovden.metrics.temporal_error`: warped frame-to-frame differences against the
reference's, outside disocclusions given by :func:`fovden.warp.validity_mask`), pooled per
sequence and averaged over sequences. A second table gives our per-layer relMSE (the paper's
Fig. 3): layer i's output against the 2x2-averaged reference, and layer 1's output
downsampled to layer i against the same.

Command line (also ``scripts/validate_weights.py``)::

    python -m fovden.train.validate --val /work/data/val --weights src/fovden/weights/default.pt \
        --run /work/runs/default --train-data /work/data/train --record src/fovden/weights/TRAINING.md
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import sys
import time
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Any, Sequence as Seq

import torch

from ..errors import FovdenError
from ..report_format import finite_mean, format_number
from ..sequence import Sequence, open_sequence
from .data import find_sequences

METHODS = ("noisy", "ours", "oidn")
METHOD_LABELS = {"noisy": "noisy input", "ours": "ours (fovden)", "oidn": "OIDN 2 high, albedo+normal, cleanAux"}


@dataclass
class SequenceScores:
    """Per-method scores of one sequence: frame means of relMSE/PSNR/SSIM, pooled temporal error."""

    name: str
    frames: int
    size: tuple[int, int]
    scores: dict[str, dict[str, float]] = field(default_factory=dict)
    layer_relmse: list[float] = field(default_factory=list)           # ours, layer i vs down(ref)
    layer_relmse_from_full: list[float] = field(default_factory=list)  # down(ours layer 1) vs down(ref)
    seconds: dict[str, float] = field(default_factory=dict)


#: Mean over sequences (or log rows): NaN (not measured) is skipped, an infinite value wins,
#: NaN when nothing is left (the table's numbers are floats).
_mean = partial(finite_mean, empty=math.nan)


@torch.no_grad()
def evaluate_sequence(seq: Sequence, model, oidn, max_frames: int | None = None) -> SequenceScores:
    """Score noisy / ours / OIDN on one sequence (whole frames, CPU).

    A thin view of :func:`fovden.evaluate.evaluate_sequence` (the ``fovden eval`` code path, so
    the training record and the eval report measure the same way); "ours" is the full-mode
    network, FovVideoVDP is skipped.
    """
    from ..evaluate import EvalConfig
    from ..evaluate import evaluate_sequence as eval_sequence
    from ..infer import FoveatedDenoiser

    if not seq.has_reference:
        raise FovdenError(f"{seq.path}: has no reference.R/G/B; validation needs references")
    full = FoveatedDenoiser(model=model, full=True)
    fov = FoveatedDenoiser(model=model)
    res = eval_sequence(seq.path, full=full, foveated=fov, oidn=oidn,
                        config=EvalConfig(frames=max_frames, fvvdp=False), progress=False, log=lambda *a: None)
    n = res["frames"]
    result = SequenceScores(seq.path.name, n, (seq.width, seq.height))
    for ours_name, eval_name in (("noisy", "noisy"), ("ours", "full"), ("oidn", "oidn")):
        row = res["metrics"][eval_name]
        result.scores[ours_name] = {k: (math.nan if row.get(k) is None else row[k])
                                    for k in ("relmse", "psnr", "ssim", "temporal")}
    for name, eval_name in (("ours", "full"), ("oidn", "oidn")):
        result.seconds[name] = res["median_ms"].get(eval_name, math.nan) * n / 1000.0
    layers = sorted(res["per_layer"], key=int)
    result.layer_relmse = [res["per_layer"][k]["test1"] for k in layers]
    result.layer_relmse_from_full = [res["per_layer"][k]["test2"] for k in layers]
    return result


@dataclass
class ValidationTable:
    """Scores of every validation sequence and their means."""

    sequences: list[SequenceScores]

    def mean(self, method: str, key: str) -> float:
        return _mean([s.scores[method][key] for s in self.sequences])

    def layer_means(self) -> tuple[list[float], list[float]]:
        n = len(self.sequences[0].layer_relmse)
        return ([_mean([s.layer_relmse[i] for s in self.sequences]) for i in range(n)],
                [_mean([s.layer_relmse_from_full[i] for s in self.sequences]) for i in range(n)])

    def to_dict(self) -> dict[str, Any]:
        return {"mean": {m: {k: self.mean(m, k) for k in ("relmse", "psnr", "ssim", "temporal")} for m in METHODS},
                "sequences": [s.__dict__ for s in self.sequences]}


def evaluate(paths: Seq[str | Path], model, max_frames: int | None = None, oidn_quality: str = "high",
             progress: bool = True) -> ValidationTable:
    """:func:`evaluate_sequence` over ``paths`` with one OIDN filter."""
    from tqdm import tqdm

    from ..baselines.oidn import OIDNDenoiser

    results = []
    with OIDNDenoiser(oidn_quality, num_threads=torch.get_num_threads()) as oidn:
        for p in tqdm(list(paths), desc="validating", unit="seq", disable=not progress):
            results.append(evaluate_sequence(open_sequence(p), model, oidn, max_frames))
    return ValidationTable(results)


# ----------------------------------------------------------------------------- the record

#: The record prints significant digits: its figures span 1e-4 (relMSE) to 1e2 (PSNR).
_fmt = partial(format_number, notation="g")


def markdown_table(table: ValidationTable) -> str:
    """The main table (means over the validation sequences) as Markdown."""
    lines = ["| method | relMSE | PSNR (dB, tone-mapped) | SSIM (tone-mapped) | temporal error |",
             "|---|---|---|---|---|"]
    for m in METHODS:
        lines.append(f"| {METHOD_LABELS[m]} | {_fmt(table.mean(m, 'relmse'))} | {_fmt(table.mean(m, 'psnr'))} | "
                     f"{_fmt(table.mean(m, 'ssim'))} | {_fmt(table.mean(m, 'temporal'))} |")
    return "\n".join(lines)


def layer_table(table: ValidationTable) -> str:
    own, full = table.layer_means()
    lines = ["| layer | relMSE, layer i's output vs down(ref) | relMSE, down(layer 1 output) vs down(ref) |",
             "|---|---|---|"]
    for i, (a, b) in enumerate(zip(own, full), start=1):
        lines.append(f"| {i} | {_fmt(a)} | {_fmt(b)} |")
    return "\n".join(lines)


def per_sequence_table(table: ValidationTable) -> str:
    lines = ["| sequence | frames | size | relMSE noisy / ours / OIDN | temporal noisy / ours / OIDN |",
             "|---|---|---|---|---|"]
    for s in table.sequences:
        r = " / ".join(_fmt(s.scores[m]["relmse"]) for m in METHODS)
        t = " / ".join(_fmt(s.scores[m]["temporal"]) for m in METHODS)
        lines.append(f"| {s.name} | {s.frames} | {s.size[0]}x{s.size[1]} | {r} | {t} |")
    return "\n".join(lines)


def data_recipe(train_dir: str | Path | None, before: float | None = None) -> str:
    """Summary of the training sequences from their ``sequence.json`` files.

    ``before``: a POSIX time; only sequences whose ``sequence.json`` is older count (those a
    run started at that time can have loaded, as renderers write it last).
    """
    if not train_dir:
        return "(training data folder not given)"
    paths = find_sequences(train_dir)
    note = ""
    if before is not None:
        kept = [p for p in paths if (p / "sequence.json").stat().st_mtime < before]
        note = (f" (those finished before the run started, {time.strftime('%H:%M:%S UTC', time.gmtime(before))}; "
                f"the folder now holds {len(paths)})")
        paths = kept or paths
    seqs = [open_sequence(p) for p in paths]
    sizes = sorted({f"{s.width}x{s.height}" for s in seqs})
    frames = sum(len(s) for s in seqs)
    spp = sorted({str(s.info.spp) for s in seqs})
    ref = sorted({str(s.info.reference_spp) for s in seqs})
    scenes = sorted({str(s.info.scene) for s in seqs})
    extra = sorted({k for s in seqs for k in s.info.meta} - {"format", "version", "width", "height", "frame_count",
                                                               "frames", "fps", "spp", "reference_spp", "scene"})
    out = [f"- {len(seqs)} sequences{note}, {frames} frames in total, size {', '.join(sizes)}",
           f"- input spp {', '.join(spp)}; reference spp {', '.join(ref)}",
           f"- scenes: {', '.join(scenes[:12])}{' ...' if len(scenes) > 12 else ''}"]
    first = seqs[0].info.meta
    if "renderer" in first:
        out.append(f"- renderer (first sequence): {json.dumps(first['renderer'])}")
    summaries = [s.info.meta.get("scene_summary") for s in seqs if isinstance(s.info.meta.get("scene_summary"), dict)]
    if summaries:
        motions = sorted({str(m.get("camera_motion")) for m in summaries})
        envs = sorted({str(m.get("environment")) for m in summaries})
        mats = sorted({o.get("material") for m in summaries for o in m.get("objects", []) if isinstance(o, dict)})
        out.append(f"- camera motions: {', '.join(motions)}; environments: {', '.join(envs)}; "
                   f"materials: {', '.join(str(m) for m in mats)}")
    elif extra:
        out.append("- other sequence.json keys: " + ", ".join(extra))
    return "\n".join(out)


def run_summary(run_dir: str | Path | None, payload_meta: dict[str, Any]) -> str:
    """Steps, wall time, configuration and final losses from the checkpoint meta and RUN/log.csv."""
    meta = payload_meta or {}
    cfg = meta.get("train_config", {})
    lines = [f"- steps: {meta.get('step', 'n/a')}; training wall time: "
             f"{_fmt(float(meta.get('wall_s', math.nan)) / 60, 3)} min (summed over resumes)"]
    if cfg.get("init"):
        lines[0] += " - this run's alone"
        lines.append(f"- a new run (fresh optimizer and learning-rate schedule) started from the weights "
                     f"`{cfg['init']}` (`fovden train --init`); their own training is in the notes above")
    for entry in meta.get("data_log", []):
        lines.append(f"- from step {entry['step']}: trained on {entry['sequences']} sequences "
                     f"({entry['frames']} frames, {entry['clips']} clips)")
    if cfg:
        net = cfg.get("network", {})
        crop = "whole frames" if cfg.get("crop") == 0 else f"crop {cfg.get('crop')} px"
        lines.append(f"- clips: batch {cfg.get('batch_size')} x T={cfg.get('frames')} frames, "
                     f"{crop}, random flips/rotations{thin_text(cfg)}{augment_text(cfg)}; Adam lr {cfg.get('lr')} with "
                     f"{cfg.get('warmup_steps')} warm-up steps + cosine to {cfg.get('min_lr_ratio')}x; "
                     f"grad clip {cfg.get('grad_clip')}")
        demod = "per-scale" if net.get("demodulate_per_scale") else "legacy (before per-scale)"
        length = "with" if net.get("history_length") else "without"
        acc = (f", filtering the accumulated input (blend max({net.get('accumulate_alpha_min')}, 1/n))"
               if net.get("accumulate_input") else "")
        if net.get("energy_window"):
            kc = net.get("energy_window_coarsest") or net["energy_window"]
            acc += (f", energy renormalisation over {net['energy_window']}x{net['energy_window']} windows "
                    f"({kc}x{kc} at the coarsest scale; ratio within 1/{net.get('energy_ratio_max')}.."
                    f"{net.get('energy_ratio_max')})")
        if net.get("input_std"):
            acc += ", reading accum.relstd (the accumulated input's relative standard deviation)"
        if net.get("band_gain"):
            acc += ", the detail band gain b (compositor.b) at scales 1..N-1"
        if net.get("domain_mask"):
            acc += ", kernels masked to each pixel's surface domain (sky / blank albedo / surface)"
        lines.append(f"- network: widths {net.get('widths')}, {net.get('convs_per_level')} convs/level, "
                     f"{net.get('n_scales')} scales, {demod} demodulation, {length} the history length "
                     f"feature{acc}; loss {cfg.get('loss')}")
        if cfg.get("freeze_scales") or cfg.get("detach_coarse"):
            lines.append(f"- scales kept fixed: {list(cfg.get('freeze_scales') or []) or 'none'}; each scale "
                         f"trained on its own loss only (--detach-coarse): {'yes' if cfg.get('detach_coarse') else 'no'}")
    log = Path(run_dir) / "log.csv" if run_dir else None
    if log is not None and log.is_file():
        with log.open(newline="") as f:
            rows = list(csv.DictReader(f))
        train_rows = [r for r in rows if r.get("loss")]
        val_rows = [r for r in rows if r.get("val_loss")]
        if train_rows:
            tail = train_rows[-5:]
            lines.append(f"- final training loss (noisy: a few bright pixels per clip dominate it; the validation "
                         f"loss below is the comparable curve) (mean of the last {len(tail)} log rows, step "
                         f"{tail[-1]['step']}): {_fmt(_mean([float(r['loss']) for r in tail]))}; first logged: "
                         f"{_fmt(float(train_rows[0]['loss']))} (step {train_rows[0]['step']})")
            sps = [float(r["steps_per_s"]) for r in train_rows if r.get("steps_per_s")]
            if sps:
                lines.append(f"- speed: {_fmt(_mean(sps), 3)} steps/s on average")
        if val_rows:
            lines.append(f"- validation loss (same loss, fixed centre crops): "
                         + ", ".join(f"{_fmt(float(r['val_loss']))} @ {r['step']}" for r in val_rows[-6:]))
    return "\n".join(lines)


def verdict(table: ValidationTable) -> str:
    """Where the network stands against issue #4's goals (temporal < OIDN, relMSE <= 1.5x OIDN)."""
    ours_r, oidn_r = table.mean("ours", "relmse"), table.mean("oidn", "relmse")
    ours_t, oidn_t = table.mean("ours", "temporal"), table.mean("oidn", "temporal")
    ratio = ours_r / oidn_r if oidn_r > 0 else math.nan
    t_ok = "beats" if ours_t < oidn_t else "does NOT beat"
    r_ok = "within" if ratio <= 1.5 else "NOT within"
    return (f"Ours {t_ok} OIDN on temporal error ({_fmt(ours_t)} vs {_fmt(oidn_t)}) and its relMSE is "
            f"{_fmt(ratio, 3)}x OIDN's ({r_ok} the 1.5x goal).")


def _run_start(run_dir) -> float | None:
    """When the run (last) started: the time of ``RUN/config.json``, written at every start."""
    cfg = Path(run_dir) / "config.json" if run_dir else None
    return cfg.stat().st_mtime if cfg is not None and cfg.is_file() else None


def thin_text(cfg: dict[str, Any]) -> str:
    """The clips line's note on sample thinning (``--thin-input``), empty when it was off."""
    q = float(cfg.get("thin_input", 0.0) or 0.0)
    if q <= 0:
        return ""
    return (f", {q:g} of the clips' colour thinned (Russian roulette, keep probability "
            f"U({cfg.get('thin_keep_min')}, 1), `--thin-input`)")


def augment_text(cfg: dict[str, Any]) -> str:
    """The clips line's note on the exposure / colour augmentation (``--augment-exposure``,
    ``--augment-colour``), empty when both were off."""
    parts = []
    e = float(cfg.get("augment_exposure", 0.0) or 0.0)
    if e > 0:
        parts.append(f"radiance scaled by 2^U(-{e:g}, {e:g}) per clip (`--augment-exposure`)")
    if cfg.get("augment_colour"):
        parts.append("RGB channels permuted per clip (`--augment-colour`)")
    return "".join(f", {p}" for p in parts)


def loss_text(meta: dict[str, Any]) -> str:
    """The "Loss:" paragraph of the record, from the last run's loss config (``meta``)."""
    loss = meta.get("train_config", {}).get("loss", {})
    k = int(loss.get("reference_floor", 0) or 0)
    box = f"leave-one-out {k}x{k} mean" if loss.get("floor_exclude_centre") else f"{k}x{k} box mean"
    if k and loss.get("floor_only"):
        denom = f"`(x - r)^2 / (sg(m)^2 + 0.01)`, m = the reference's {box} (`--loss-floor-only`)"
    elif k:
        denom = f"`(x - r)^2 / (max(sg(x), sg(m))^2 + 0.01)`, m = the reference's {box}"
    else:
        denom = "`(x - r)^2 / (sg(x)^2 + 0.01)`"
    weight, levels = float(loss.get("lowpass_weight", 0.0) or 0.0), tuple(loss.get("lowpass_levels", ()))
    lowpass = ""
    if weight > 0:
        factors = ", ".join(f"1/{2 ** int(k)}" for k in levels)
        lowpass = (f" + {weight:g} x the same relative L2 on output and reference both reduced by 2x2 means to\n"
                   f"{factors} (low-pass term, `--loss-lowpass-weight`; docs/method.md)")
    return (f"Loss (the last run's): Noise2Noise-style relative L2 on linear radiance, {denom}\n"
            f"(Lehtinen et al. 2018, Sec. 3.4; the floors: docs/method.md){lowpass} + the same on warped frame-to-frame\n"
            "differences (temporal), on the final output and, with the run's `coarse_weight` (listed above),\n"
            "on every coarser layer (`fovden/train/losses.py`).")


def training_record(table: ValidationTable, weights: Path, meta: dict[str, Any], run_dir, train_dirs,
                    val_dir, seconds: float, notes: list[str] | None = None) -> str:
    """The Markdown of ``weights/TRAINING.md``.

    ``train_dirs``: one training folder or a list (a run resumed on other data, in order);
    ``notes``: lines given on the command line (``--note``), listed under "Training".
    """
    n_frames = sum(s.frames for s in table.sequences)
    if train_dirs is None or isinstance(train_dirs, (str, Path)):
        train_dirs = [train_dirs]
    last = len(train_dirs) - 1   # the run's last start read the last folder; earlier ones, earlier starts
    # ... and every folder of its own --data (several joined by os.pathsep are read together)
    together = set(str(meta.get("train_config", {}).get("data") or "").split(os.pathsep))
    data = "\n\n".join(
        f"Training set (`{d}`), from the sequences' `sequence.json`:\n\n"
        + (data_recipe(d, _run_start(run_dir)) if k == last or str(d) in together else
           data_recipe(d) + "\n- (read by an earlier start of the run: how many sequences it used is in the data log "
                            "under Training)")
        for k, d in enumerate(train_dirs))
    note_lines = "".join(f"- {n}\n" for n in notes or [])
    return f"""# Training record of `{weights.name}`

Generated by `scripts/validate_weights.py` (module `fovden.train.validate`); do not edit by hand.

## Data

{data}

Validation set (`{val_dir}`):

{data_recipe(val_dir)}

## Training

{note_lines}{run_summary(run_dir, meta)}

{loss_text(meta)}

## Validation

{len(table.sequences)} sequences from `{val_dir}`, {n_frames} frames, whole frames at the
sequences' own spp. relMSE = `mean((x-r)^2/(r^2+0.01))` on linear radiance; PSNR / SSIM on
the tone map of `fovden/tonemap.py` (Reinhard per channel + sRGB); temporal error =
MSE of tone-mapped warped frame-to-frame differences against the reference's, on pixels
whose reprojection is valid (`fovden.metrics.temporal_error`). Reference = the sequences'
`reference` layer (itself a finite-spp render, so every number includes its noise).

{markdown_table(table)}

{verdict(table)}

Per-layer relMSE of ours (cf. the paper's Fig. 3):

{layer_table(table)}

Per sequence:

{per_sequence_table(table)}

Evaluation time on this 2-core CPU: {seconds:.0f} s.
"""


def _parse(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m fovden.train.validate", description=__doc__.splitlines()[0])
    p.add_argument("--val", required=True, help="validation sequences (folder of sequences or one)")
    p.add_argument("--weights", default=None, help="weights file (default: the shipped default.pt)")
    p.add_argument("--export-from", default=None, metavar="CKPT",
                   help="first strip this training checkpoint into --weights (weights + config + meta)")
    p.add_argument("--run", default=None, help="run folder (for log.csv: final losses)")
    p.add_argument("--train-data", default=None, nargs="+", metavar="DIR",
                   help="training data folder(s) (for the data recipe; several for a run resumed on other data)")
    p.add_argument("--note", action="append", default=[], metavar="TEXT",
                   help="a line for the record's Training section (repeatable), e.g. how a resumed run changed")
    p.add_argument("--record", default=None, help="write the training record (Markdown) here")
    p.add_argument("--json", default=None, help="also write the table as JSON here")
    p.add_argument("--max-frames", type=int, default=None, help="frames per validation sequence (default: all)")
    p.add_argument("--threads", type=int, default=None, help="torch / OIDN threads")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    """Export (optional), evaluate, print the table and write the record; returns an exit status."""
    from ..model.network import default_weights_path, load_checkpoint
    from .trainer import export_weights

    args = _parse(argv)
    try:
        if args.threads:
            torch.set_num_threads(args.threads)
        weights = Path(args.weights) if args.weights else default_weights_path()
        if args.export_from:
            export_weights(args.export_from, weights)
            print(f"exported {args.export_from} -> {weights} ({weights.stat().st_size / 1e6:.2f} MB)")
        model, payload = load_checkpoint(weights)
        t0 = time.time()
        table = evaluate(find_sequences(args.val), model, args.max_frames)
        seconds = time.time() - t0
    except FovdenError as exc:
        print(f"validate: error: {exc}", file=sys.stderr)
        return 2
    print(markdown_table(table))
    print(verdict(table))
    print(layer_table(table))
    if args.json:
        Path(args.json).write_text(json.dumps(table.to_dict(), indent=2, default=str) + "\n")
    if args.record:
        text = training_record(table, weights, payload.get("meta", {}), args.run, args.train_data, args.val, seconds,
                               args.note)
        Path(args.record).write_text(text)
        print(f"wrote {args.record}")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
