"""``fovden foveation``: report (and optionally draw) the foveation layout of a frame."""

from __future__ import annotations

import argparse
import dataclasses

from .. import foveation as fov
from ..errors import FovdenError
from ..foveation_plot import draw_layer_map
from ..images import read_display_image, resize_image, write_png
from .common import add_display, add_gaze, add_json, resolve_display, write_json

HELP = "report the foveation layout (w*, eccentricities, radii, core boxes) for a display and gaze"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    d = fov.Display()
    add_gaze(parser)
    parser.add_argument("--width", type=int, default=None,
                        help="frame width in pixels (default: the background's, else the display's)")
    parser.add_argument("--height", type=int, default=None,
                        help="frame height in pixels (default: the background's, else the display's)")
    g = parser.add_argument_group("display (Guenther et al. 2012 defaults; the flags below override --display's values)")
    add_display(g)
    g.add_argument("--display-width-cm", type=float, default=None, help=f"screen width, cm ({d.width_cm})")
    g.add_argument("--distance-cm", type=float, default=None, help=f"viewing distance, cm ({d.distance_cm})")
    g.add_argument("--display-width-px", type=int, default=None, help=f"display width, px ({d.width_px})")
    g.add_argument("--display-height-px", type=int, default=None, help=f"display height, px ({d.height_px})")
    g.add_argument("--w0", type=float, default=None, help="foveal MAR w0, degrees (1/48)")
    g.add_argument("--m", type=float, default=None, help=f"MAR slope m ({d.m})")
    g.add_argument("--w-star", type=float, default=None,
                   help="display angular resolution w*, degrees (default: 2 pixels at the screen centre)")
    parser.add_argument("--band", type=float, default=None,
                        help="smoothstep fade width in frame pixels, all layers "
                        f"(default: {fov.BAND_FRACTION} x each radius, see --band-fraction)")
    parser.add_argument("--band-fraction", type=float, default=fov.BAND_FRACTION,
                        help=f"fade width as a fraction of each radius when --band is not given ({fov.BAND_FRACTION})")
    parser.add_argument("--align", type=int, default=1, help="align core boxes to multiples of A layer pixels (1)")
    add_json(parser)
    parser.add_argument("--png", default=None, metavar="FILE", help="draw the layer map to FILE (PNG)")
    parser.add_argument("--background", default=None, metavar="IMAGE",
                        help="frame (EXR or PNG) to draw the layer map over (default: grey canvas)")


def run(args: argparse.Namespace) -> int:
    flags = dict(width_cm=args.display_width_cm, distance_cm=args.distance_cm, width_px=args.display_width_px,
                 height_px=args.display_height_px, w0_deg=args.w0, m=args.m, w_star_deg=args.w_star)
    display = dataclasses.replace(resolve_display(args.display), **{k: v for k, v in flags.items() if v is not None})
    background = read_display_image(args.background) if args.background else None
    default_h, default_w = background.shape[:2] if background is not None else (display.height_px, display.width_px)
    width = args.width if args.width is not None else default_w
    height = args.height if args.height is not None else default_h
    if width < 1 or height < 1:
        raise FovdenError(f"--width/--height must be positive, got {width}x{height}")
    gaze = args.gaze.resolve(width, height)
    layout = fov.make_layout(width, height, gaze, display, band=args.band, band_fraction=args.band_fraction)
    report = fov.foveation_report(layout, display, align=args.align)
    if args.json != "-":
        print(format_report(report))
    write_json(args.json, report)
    if args.png:
        if background is not None:
            background = resize_image(background, width, height)
        write_png(args.png, draw_layer_map(layout, background, align=args.align))
    return 0


def format_report(report: dict) -> str:
    """The human-readable table of a :func:`fovden.foveation.foveation_report`."""
    d, f = report["display"], report["frame"]
    lines = [
        f"display  {d['width_px']}x{d['height_px']} px, {d['width_cm']:g} cm wide at {d['distance_cm']:g} cm "
        f"({d['px_per_cm']:.2f} px/cm); w0 = {d['w0_deg']:.5f} deg, m = {d['m']:g}, "
        f"w* = {d['w_star_deg']:.5f} deg ({'derived' if d['w_star_derived'] else 'given'})",
        f"frame    {f['width']}x{f['height']} px (x{f['scale_to_display']:g} of the display), "
        f"gaze = ({report['gaze'][0]:g}, {report['gaze'][1]:g}), band = "
        + (f"{report['band_value']:g} x r_i" if report["band"] == "fraction" else f"{report['band_value']:g} px")
        + f", align = {report['align']}",
        "",
        f"{'layer':>5} {'scale':>5} {'e_i deg':>8} {'r_i disp':>9} {'r_i frame':>10} {'band':>7} "
        f"{'size':>11} {'core box (layer px)':>24} {'coverage':>9}",
    ]
    for L in report["layers"]:
        num = lambda v, fmt: "-" if v is None else format(v, fmt)  # noqa: E731
        box = "none" if L["core_box"] is None else "[{}, {}, {}, {})".format(*L["core_box"])
        lines.append(
            f"{L['layer']:>5} {L['scale']:>5} {num(L['eccentricity_deg'], '.3f'):>8} "
            f"{num(L['radius_display_px'], '.1f'):>9} {num(L['radius_frame_px'], '.1f'):>10} "
            f"{num(L['band_frame_px'], '.1f'):>7} {'{}x{}'.format(*L['size']):>11} {box:>24} "
            f"{L['coverage']:>9.4f}"
        )
    lines += ["", f"pixels: {report['full_pixels']} in all layers, {report['core_pixels']} in core boxes; "
              f"speed-up bound {report['speedup_bound']:.2f}x"]
    return "\n".join(lines)
