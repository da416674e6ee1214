"""``fovden view SEQ_DIR``: a live browser viewer where the pointer (or an eye tracker) is the gaze."""

from __future__ import annotations

from pathlib import Path

from . import common
from ..errors import FovdenError

HELP = "watch a sequence denoised live in the browser, foveated around the pointer or an eye tracker's gaze"


def add_arguments(p) -> None:
    p.add_argument("seq_dir", metavar="SEQ_DIR", help="input sequence folder (sequence.json + frames)")
    p.add_argument("--port", type=int, default=8765, help="TCP port (default 8765; 0 = any free port)")
    p.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1, this machine only)")
    p.add_argument("--weights", metavar="FILE", help="checkpoint (default: the shipped weights)")
    common.add_device(p)
    common.add_display(p)
    p.add_argument("--quality", type=int, default=85, metavar="Q", help="JPEG quality of the streamed frames, 1-95 (default 85)")
    p.add_argument("--record", metavar="FILE", help="write each session's gaze, one row pass,frame,x,y per frame "
                   "denoised (session n > 1: FILE's stem + '-n'); `fovden denoise --gaze-file FILE` replays a pass")
    p.add_argument("--gaze-file", metavar="FILE", help="play this gaze trace (frame,x,y or pass,frame,x,y) instead of "
                   "the pointer (the page can switch back)")
    p.add_argument("--oidn-quality", choices=("fast", "balanced", "high"), default="high",
                   help="OIDN quality of the 'oidn' view (default high)")
    p.add_argument("--cache-dir", metavar="DIR", help="where OIDN results are cached (default $XDG_CACHE_HOME/fovden "
                   "or ~/.cache/fovden; never inside the sequence)")
    p.add_argument("--no-full", action="store_true", help="do not run the full (non-foveated) denoiser: no 'full' "
                   "view, and the viewer runs at the foveated denoiser's speed")
    p.add_argument("--dump-frames", metavar="DIR", help="also write every denoised frame's float radiance as EXR "
                   "(DIR/s<session>/pass<p>/{foveated,full}/frame_NNNN.exr), for tests and offline checks")


def run(args) -> int:
    try:
        import starlette  # noqa: F401
        import uvicorn  # noqa: F401
    except ImportError as exc:
        raise FovdenError(f"fovden view needs the viewer's web server ({exc.name} is missing): "
                          "pip install 'fovden[view]'") from None
    from ..infer import FoveatedDenoiser
    from ..sequence import open_sequence
    from ..viewer.frames import OIDNCache, default_cache_dir
    from ..viewer.gaze import GazeTrace
    from ..viewer.server import bind_socket, serve
    from ..viewer.session import Shared, ViewerOptions

    if not 1 <= args.quality <= 95:
        raise FovdenError(f"--quality {args.quality}: choose a JPEG quality from 1 to 95")
    if not 0 <= args.port <= 65535:
        raise FovdenError(f"--port {args.port}: choose a port from 1 to 65535 (0 = any free port)")
    seq = open_sequence(args.seq_dir)
    seq.check_headers(["color", "albedo", "normal", "depth", "motion"])
    trace = GazeTrace(args.gaze_file, len(seq), seq.width, seq.height) if args.gaze_file else None
    record = Path(args.record) if args.record else None
    if record is not None:
        if record.is_dir():
            raise FovdenError(f"--record {record} is a folder; give a file name like gaze-rec.csv")
        record.parent.mkdir(parents=True, exist_ok=True)
    dump = Path(args.dump_frames) if args.dump_frames else None
    if dump is not None and (dump.resolve() == seq.info.path.resolve() or seq.info.path.resolve() in dump.resolve().parents):
        raise FovdenError(f"--dump-frames {dump} is inside the input sequence; choose another folder")
    device = common.resolve_device(args.device)
    display = common.resolve_display(args.display)
    sock = bind_socket(args.host, args.port)   # a port in use fails here, before the network loads
    try:
        model = FoveatedDenoiser(weights=args.weights, display=display, device=device, sanitize=False).model
        oidn = OIDNCache(seq, args.cache_dir or default_cache_dir(), args.oidn_quality, device=str(device))
        options = ViewerOptions(jpeg_quality=args.quality, record=record, dump_frames=dump, full=not args.no_full,
                                display=display)
        common.log_display(display, args.display, [(seq.width, seq.height)], model.n_scales)
        shared = Shared(seq, model, device, oidn, options, trace)
    except BaseException:
        sock.close()
        raise
    host, port = sock.getsockname()[:2]
    shown = f"[{host}]" if ":" in host else host
    serve(shared, sock, f"http://{shown}:{port}/")
    return 0
