"""``fovden train``: train the multi-scale temporal denoiser on rendered sequences.

Multi-process / multi-GPU: launch with ``torchrun --nproc-per-node N -m fovden.cli train ...``
(or the ``fovden`` script under torchrun); see :mod:`fovden.train.trainer`.
"""

from __future__ import annotations

import argparse
import os

HELP = "train the denoising network on sequences with references (supports torchrun / DDP)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from ..train.trainer import AMP_MODES, TrainConfig

    d = TrainConfig(data="", out="")
    parser.add_argument("--data", required=True, metavar="DIR",
                        help="training sequences: one sequence directory or a folder of them")
    parser.add_argument("--val", metavar="DIR", default=None, help="validation sequences (same forms as --data)")
    parser.add_argument("--out", required=True, metavar="RUN",
                        help="run folder: checkpoint.pt, log.csv, config.json")
    parser.add_argument("--steps", type=int, default=d.steps, help=f"total optimizer steps (default {d.steps})")
    parser.add_argument("--resume", action="store_true",
                        help="continue from RUN/checkpoint.pt when it exists (otherwise start)")
    parser.add_argument("--batch-size", type=int, default=d.batch_size,
                        help=f"clips per step and process (default {d.batch_size})")
    parser.add_argument("--crop", type=int, default=d.crop, help=f"square crop in pixels, 0 = whole frames (default {d.crop})")
    parser.add_argument("--frames", type=int, default=d.frames, help=f"clip length T (default {d.frames})")
    parser.add_argument("--lr", type=float, default=d.lr, help=f"Adam peak learning rate (default {d.lr})")
    parser.add_argument("--warmup", type=int, default=d.warmup_steps, help=f"warm-up steps (default {d.warmup_steps})")
    parser.add_argument("--device", choices=("cpu", "cuda"), default=None,
                        help="compute device (default: cuda if available, else cpu)")
    parser.add_argument("--workers", type=int, default=d.workers, help=f"data loader processes (default {d.workers})")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads per process (default: torch's)")
    parser.add_argument("--val-every", type=int, default=d.val_every,
                        help=f"validation every M steps, 0 = at the end only (default {d.val_every})")
    parser.add_argument("--val-clips", type=int, default=d.val_clips, help=f"validation clips (default {d.val_clips})")
    parser.add_argument("--val-crop", type=int, default=d.val_crop,
                        help=f"validation centre crop in pixels, 0 = whole frames (default {d.val_crop})")
    parser.add_argument("--val-frames", type=int, default=None, metavar="T",
                        help="validation clip length (default: --frames), e.g. for selection sequences "
                             "shorter than the training unroll")
    parser.add_argument("--ckpt-every", type=int, default=d.ckpt_every, help=f"checkpoint every K steps (default {d.ckpt_every})")
    parser.add_argument("--keep-every", type=int, default=d.keep_every, metavar="K",
                        help="also keep the weights of steps K, 2K, .. as RUN/stepN.pt, to choose one on the "
                             "selection set afterwards (default 0: none)")
    parser.add_argument("--log-every", type=int, default=d.log_every, help=f"CSV row every N steps (default {d.log_every})")
    parser.add_argument("--config-widths", type=int, nargs="+", default=None, metavar="C",
                        help="UNet channels per level, finest first (default: NetworkConfig's)")
    parser.add_argument("--scale-widths", nargs="+", default=None, metavar="C,C,..",
                        help="per-scale UNet widths, scale 1 first, one comma list per scale, e.g. "
                             "'24,32,48 16,24,32 16,24,32 16,24' (default: --config-widths at every scale)")
    parser.add_argument("--scale-convs", type=int, nargs="+", default=None, metavar="K",
                        help="per-scale 3x3 convolutions per UNet level, scale 1 first (default: 2 everywhere)")
    parser.add_argument("--prediction", choices=("kernel", "direct"), default=None,
                        help="what each scale's UNet predicts: normalised per-pixel kernels over its noisy "
                             "input and history in the linear domain (kernel, the default of new networks) "
                             "or log-illumination (direct, the weights before issue 12)")
    parser.add_argument("--kernel-size", type=int, default=None, metavar="K",
                        help="kernel prediction: window over the noisy input (odd, default 5)")
    parser.add_argument("--amp", choices=AMP_MODES, default="none", help="mixed precision on CUDA (unverified)")
    parser.add_argument("--compile", action="store_true", help="torch.compile the network on CUDA (unverified)")
    parser.add_argument("--seed", type=int, default=d.seed, help=f"random seed (default {d.seed})")
    parser.add_argument("--coarse-weight", type=float, default=d.loss.coarse_weight,
                        help=f"loss weight of every coarser layer (default {d.loss.coarse_weight})")
    parser.add_argument("--temporal-weight", type=float, default=d.loss.temporal_weight,
                        help=f"weight of the temporal loss term (default {d.loss.temporal_weight})")
    parser.add_argument("--loss-reference-floor", type=int, default=d.loss.reference_floor, metavar="K",
                        help="K > 0: the relative loss's denominator is max(output, K x K mean of the reference), "
                             "so fireflies of few-sample references do not dominate (default 0: Eq. 1 as written)")
    parser.add_argument("--loss-floor-exclude-centre", action="store_true",
                        help="with --loss-reference-floor: leave the pixel itself out of the box mean, so the "
                             "loss's weight does not depend on its own noisy target (unbiased; docs/method.md)")
    parser.add_argument("--loss-floor-only", action="store_true",
                        help="with --loss-reference-floor: the denominator is the reference's K x K mean alone, "
                             "not max(output, mean), so a bright speckle costs as much as a hole (docs/method.md)")
    parser.add_argument("--loss-lowpass-weight", type=float, default=d.loss.lowpass_weight, metavar="W",
                        help="weight of the low-pass loss term: the relative L2 of output and reference both "
                             "reduced by 2x2 means to 1/4, 1/8, 1/16 (--loss-lowpass-levels); it penalises blotches "
                             f"and a lost local mean (energy) more than per-pixel noise (default {d.loss.lowpass_weight}: off)")
    parser.add_argument("--loss-lowpass-levels", type=int, nargs="+", default=list(d.loss.lowpass_levels), metavar="K",
                        help="reduction factors 2^K of the low-pass term (default: "
                             f"{' '.join(map(str, d.loss.lowpass_levels))})")
    parser.add_argument("--freeze-scales", type=int, nargs="+", default=(), metavar="K",
                        help="keep these scales' UNets fixed (1 = finest), e.g. to fine-tune only the coarse layers")
    parser.add_argument("--init", metavar="WEIGHTS", default=None,
                        help="start a new run from these weights (a weights file or a run's checkpoint.pt; "
                             "fresh optimizer and learning-rate schedule), e.g. to fine-tune the shipped "
                             "fovden/weights/default.pt; ignored when --resume finds RUN/checkpoint.pt")
    parser.add_argument("--demodulation", choices=("per-scale", "legacy"), default=None,
                        help="how coarse scales demodulate illumination and history: by the albedo "
                             "averaged to the scale (per-scale, the default of new networks) or before "
                             "averaging (legacy, weights before v9); with --init it overrides the weights' "
                             "setting (their shapes are the same)")
    parser.add_argument("--history-length", action=argparse.BooleanOptionalAction, default=None,
                        help="give every scale the per-pixel history length (1 / frames since the pixel was "
                             "disoccluded, clamped at 32: the default of new networks); with --init weights "
                             "trained without it, the channel is added with zero weights, so training starts "
                             "from exactly what they computed; --no-history-length: a network without it "
                             "(the 10 features before it)")
    parser.add_argument("--detach-coarse", action="store_true",
                        help="feed each finer scale its coarser result without gradient, so every scale's "
                             "UNet learns only from its own output's loss (the standalone layers of the "
                             "paper's Fig. 3; with --freeze-scales 1 the finest UNet runs without a graph)")
    parser.add_argument("--unmodulated-blank-albedo", action=argparse.BooleanOptionalAction, default=None,
                        help="do not demodulate surfaces whose albedo is blank (emitters, windows with a black "
                             "BSDF; features.unmodulated_albedo): the default of new networks; with --init it "
                             "overrides the weights' setting (shapes are the same)")
    parser.add_argument("--accumulate-input", action=argparse.BooleanOptionalAction, default=None,
                        help="filter the noisy input accumulated over time, as SVGF does (blend weight "
                             "max(0.2, 1 / n), n the frames since disocclusion; needs the history length; "
                             "docs/method.md); with --init it overrides the weights' setting (shapes are the same)")
    parser.add_argument("--energy-window", type=int, default=None, metavar="K",
                        help="energy renormalisation: every scale's result is rescaled so that its K x K local "
                             "mean (linear) matches the coarser result's, the coarsest scale's its noisy input's "
                             "(K odd; 0: off, the default of new networks); with --init it overrides the "
                             "weights' setting (no new weights; docs/method.md)")
    parser.add_argument("--input-std", action=argparse.BooleanOptionalAction, default=None,
                        help="with --accumulate-input: every scale also reads accum.relstd, the relative standard "
                             "deviation of the samples the accumulated input averages (SVGF's moments; "
                             "docs/method.md); with --init weights without it, the input is added with zero "
                             "weights (training starts from what they computed)")
    parser.add_argument("--domain-mask", action=argparse.BooleanOptionalAction, default=None,
                        help="kernel prediction: the kernels, the history kernel and the compositor's coarse term "
                             "stay within each pixel's surface domain (sky / blank albedo / surface; "
                             "docs/method.md); on for new networks; with --init it overrides the weights' "
                             "setting (no new weights)")
    parser.add_argument("--exposure-key", type=float, default=None, metavar="KEY",
                        help="every training clip (and, at inference, every sequence) is scaled by its input "
                             "exposure, KEY / the log-average luminance of its first frame (Intel Open Image "
                             "Denoise's autoexposure; docs/method.md), and the output divided by it; 0: off; "
                             "default: the --init / resumed weights' setting, 0.18 for new networks")
    parser.add_argument("--band-gain", action=argparse.BooleanOptionalAction, default=None,
                        help="kernel prediction: every scale with a coarser one also predicts the gain b in "
                             "[0, 1] of its filtered result's detail band (compositor.b), so a flat, noisy "
                             "region can take the coarser scale's result alone (docs/method.md); with --init "
                             "weights without it, the output is added with zero weights (b = 0.953: training starts "
                             "from what they computed, 5 %% of the finer scales' detail band off)")
    parser.add_argument("--energy-window-coarsest", type=int, default=None, metavar="K",
                        help="the coarsest scale's energy window, whose target is the noisy input (K odd; "
                             "default: --energy-window's)")
    parser.add_argument("--thin-input", type=float, default=d.thin_input, metavar="Q",
                        help="sample thinning: with probability Q a training clip's 1-spp colour is thinned "
                             "(Russian roulette, color * Bernoulli(p) / p, unbiased: p ~ U(--thin-keep-min, 1)), "
                             "teaching the sparse samples of dimly lit scenes (default 0: off)")
    parser.add_argument("--thin-keep-min", type=float, default=d.thin_keep_min, metavar="P",
                        help=f"smallest keep probability of a thinned clip (default {d.thin_keep_min})")
    parser.add_argument("--augment-exposure", type=float, default=d.augment_exposure, metavar="E",
                        help="exposure augmentation: each training clip's noisy colour and reference are scaled "
                             "by one factor 2**U(-E, E) (radiance has no absolute unit; a new scene can be far "
                             "brighter or darker than the training scenes; default 0: off)")
    parser.add_argument("--augment-colour", "--augment-color", dest="augment_colour",
                        action=argparse.BooleanOptionalAction, default=d.augment_colour,
                        help="colour augmentation: the R, G, B channels of each training clip's colour, albedo and "
                             "reference are permuted together by a random permutation (default: off)")
    parser.add_argument("--stop-patience", type=int, default=d.stop_patience, metavar="K",
                        help="stop when K validations in a row brought no gain (needs --val, the selection "
                             "set, and --val-every); the best weights are kept as RUN/best.pt (default 0: "
                             "run to --steps)")
    parser.add_argument("--stop-min-delta", type=float, default=d.stop_min_delta, metavar="F",
                        help=f"a gain lowers the best validation loss by at least this fraction "
                             f"(default {d.stop_min_delta})")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def _network_options(args: argparse.Namespace) -> dict:
    """NetworkConfig keyword arguments from the command line (only those given)."""
    from ..errors import FovdenError

    opts: dict = {}
    if args.config_widths:
        opts["widths"] = tuple(args.config_widths)
    if args.scale_widths:
        try:
            opts["scale_widths"] = tuple(tuple(int(c) for c in w.split(",")) for w in args.scale_widths)
        except ValueError:
            raise FovdenError(f"--scale-widths: each scale's widths are a comma list of integers, "
                              f"got {' '.join(args.scale_widths)!r}") from None
    if args.scale_convs:
        opts["scale_convs"] = tuple(args.scale_convs)
    if args.prediction:
        opts["prediction"] = args.prediction
    if args.kernel_size:
        opts["kernel_size"] = args.kernel_size
    return opts


def run(args: argparse.Namespace) -> int:
    from ..model.network import NetworkConfig
    from ..train.losses import LossConfig
    from ..train.trainer import TrainConfig, train

    if args.loss_floor_only and args.loss_reference_floor < 1:
        from ..errors import FovdenError
        raise FovdenError("--loss-floor-only needs --loss-reference-floor K (K >= 1): the denominator is "
                          "the reference's K x K mean")
    if args.loss_lowpass_weight < 0 or any(k < 1 for k in args.loss_lowpass_levels):
        from ..errors import FovdenError
        raise FovdenError(f"--loss-lowpass-weight must be >= 0 (got {args.loss_lowpass_weight}) and every "
                          f"--loss-lowpass-levels K >= 1 (got {args.loss_lowpass_levels}): K = 3 compares 8 x 8 means")
    network = NetworkConfig(**_network_options(args))
    config = TrainConfig(
        data=args.data, out=args.out, val=args.val, steps=args.steps, batch_size=args.batch_size, crop=args.crop,
        frames=args.frames, lr=args.lr, warmup_steps=args.warmup, device=args.device, workers=args.workers,
        threads=args.threads, val_every=args.val_every, val_clips=args.val_clips, val_crop=args.val_crop,
        val_frames=args.val_frames, ckpt_every=args.ckpt_every, keep_every=args.keep_every,
        log_every=args.log_every, amp=args.amp, compile=args.compile, seed=args.seed, network=network,
        freeze_scales=tuple(args.freeze_scales), detach_coarse=args.detach_coarse,
        init=args.init, demodulation=args.demodulation, history_length=args.history_length,
        blank_albedo=args.unmodulated_blank_albedo, accumulate_input=args.accumulate_input,
        energy_window=args.energy_window, energy_window_coarsest=args.energy_window_coarsest,
        band_gain=args.band_gain, domain_mask=args.domain_mask, exposure_key=args.exposure_key, input_std=args.input_std, thin_input=args.thin_input, thin_keep_min=args.thin_keep_min,
        augment_exposure=args.augment_exposure, augment_colour=args.augment_colour, stop_patience=args.stop_patience, stop_min_delta=args.stop_min_delta,
        loss=LossConfig(coarse_weight=args.coarse_weight, temporal_weight=args.temporal_weight,
                        reference_floor=args.loss_reference_floor,
                        floor_exclude_centre=args.loss_floor_exclude_centre,
                        floor_only=args.loss_floor_only, lowpass_weight=args.loss_lowpass_weight,
                        lowpass_levels=tuple(args.loss_lowpass_levels)),
    )
    result = train(config, resume=args.resume, progress=not args.no_progress)
    if int(os.environ.get("RANK", "0")) == 0:
        val = "n/a" if result.val_loss is None else f"{result.val_loss:.5g}"
        loss = "n/a" if result.loss is None else f"{result.loss:.5g}"
        print(f"trained to step {result.step} in {result.wall_s:.0f} s: loss {loss}, validation loss {val}; "
              f"checkpoint {result.checkpoint}")
    return 0
