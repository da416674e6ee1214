"""``fovden render --blend``: render a .blend with Cycles in Blender's Python, then convert.

bpy 5.0.1 (PyPI, Python 3.11) needs numpy < 2 and fovden's environment has numpy 2 with torch,
so the two live in separate interpreters: :func:`blender_python` finds one that imports ``bpy``,
:func:`render_blend_exrs` runs :mod:`fovden.blender.worker` (a script that imports only
``bpy``) in it, and :func:`render_blend` converts its EXRs with
:func:`fovden.blender.cycles.import_cycles`, the code of ``fovden import cycles``.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

from ..errors import RenderError

#: Environment variable naming the Python interpreter that has ``bpy``.
ENV_PYTHON = "FOVDEN_BLENDER_PYTHON"
WORKER = Path(__file__).with_name("worker.py")
BPY_VERSION = "5.0.1"


def _imports_bpy(python: str) -> bool:
    try:
        r = subprocess.run([python, "-c", "import bpy"], capture_output=True, timeout=120,
                           env={**os.environ, "PYTHONNOUSERSITE": "1"})
    except (OSError, subprocess.TimeoutExpired):
        return False
    return r.returncode == 0


def blender_python(check: bool = True) -> str:
    """Path of a Python interpreter that can ``import bpy``.

    In order: ``$FOVDEN_BLENDER_PYTHON``; this interpreter if it has ``bpy`` (``pip install
    'fovden[blender]'`` in an environment that takes it); ``blender/bin/python`` inside this
    virtual environment (the second venv ``make test`` creates as ``.venv/blender``). Raises :class:`RenderError` with what to do
    when there is none (or, with ``check``, when the named one cannot import ``bpy``).
    """
    named = os.environ.get(ENV_PYTHON)
    if named:
        if check and not _imports_bpy(named):
            raise RenderError(f"${ENV_PYTHON}={named} cannot 'import bpy'; install bpy=={BPY_VERSION} into it "
                              f"(Python 3.11: pip install bpy=={BPY_VERSION})")
        return named
    import importlib.util

    if importlib.util.find_spec("bpy") is not None:
        return sys.executable
    sibling = Path(sys.prefix) / "blender" / "bin" / "python"
    if sibling.is_file() and (not check or _imports_bpy(str(sibling))):
        return str(sibling)
    raise RenderError(f"no Python with Blender's bpy module: set ${ENV_PYTHON} to one (Python 3.11 with "
                      f"'pip install bpy=={BPY_VERSION}', e.g. the .venv/blender that make test creates), "
                      "or pip install 'fovden[blender]' where numpy < 2 is acceptable")


def render_blend_exrs(blend: str | os.PathLike, out: str | os.PathLike, *, frames: tuple[int, int] | None = None,
                      width: int | None = None, height: int | None = None, spp: int = 1,
                      reference_spp: int = 0, gbuffer_spp: int = 4, seed: int = 0, threads: int = 0,
                      view_layer: str | None = None, python: str | None = None,
                      quiet: bool = False, timeout: float | None = None) -> Path:
    """Run the worker: Cycles renders ``out/{gbuffer,color,reference}/frame_NNNN.exr`` and
    ``out/camera.json`` (see :mod:`fovden.blender.worker`). Returns ``out``.

    ``frames``: inclusive Blender frame numbers (default: the scene's range); ``width`` /
    ``height``: default the scene's resolution; ``threads``: Cycles CPU threads (0: Blender's
    choice). A user error in the .blend raises :class:`RenderError` with the worker's message.
    """
    blend = Path(blend)
    if not blend.is_file():
        raise RenderError(f"{blend}: no such .blend file")
    python = python or blender_python()
    cmd = [python, "-I", str(WORKER), "--blend", str(blend.resolve()), "--out", str(Path(out).resolve()),
           "--spp", str(spp), "--reference-spp", str(reference_spp), "--gbuffer-spp", str(gbuffer_spp),
           "--seed", str(seed), "--threads", str(threads)]
    if frames is not None:
        cmd += ["--frames", f"{frames[0]}:{frames[1]}"]
    if width:
        cmd += ["--width", str(width)]
    if height:
        cmd += ["--height", str(height)]
    if view_layer:
        cmd += ["--view-layer", view_layer]
    env = {**os.environ, "PYTHONNOUSERSITE": "1"}
    env.pop("PYTHONPATH", None)     # the worker must not see fovden's numpy 2 / torch
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    tail: list[str] = []
    assert proc.stdout is not None
    for line in proc.stdout:
        line = line.rstrip("\n")
        if line.startswith("fovden-blender-worker:"):
            if not quiet:
                print(line, file=sys.stderr, flush=True)
        tail = (tail + [line])[-20:]
    rc = proc.wait(timeout=timeout)
    if rc != 0:
        errors = [l.split("error: ", 1)[1] for l in tail if l.startswith("fovden-blender-worker: error:")]
        if errors:
            raise RenderError(errors[-1])
        raise RenderError(f"Blender's worker failed (exit {rc}) in {python}: " + " | ".join(tail[-3:]))
    return Path(out)


def render_blend(blend: str | os.PathLike, out_dir: str | os.PathLike, *, frames: tuple[int, int] | None = None,
                 width: int | None = None, height: int | None = None, spp: int = 1, reference_spp: int = 0,
                 gbuffer_spp: int = 4, seed: int = 0, threads: int = 0, fps: float | None = None,
                 view_layer: str | None = None, keep_exr: str | os.PathLike | None = None,
                 quiet: bool = False):
    """Render ``blend`` with Cycles and write the fovden sequence ``out_dir``.

    The raw EXRs go to ``keep_exr`` (kept) or to a temporary folder (removed). Returns the
    :class:`fovden.blender.cycles.ImportResult`.
    """
    from .cycles import import_cycles

    out_dir = Path(out_dir)
    if Path(blend).resolve().parent == out_dir.resolve():
        raise RenderError(f"{out_dir}: choose an output directory other than the .blend's own folder")
    tmp = None
    raw = Path(keep_exr) if keep_exr else Path(tmp := tempfile.mkdtemp(prefix="fovden-cycles-"))
    try:
        render_blend_exrs(blend, raw, frames=frames, width=width, height=height, spp=spp,
                          reference_spp=reference_spp, gbuffer_spp=gbuffer_spp, seed=seed, threads=threads,
                          view_layer=view_layer, quiet=quiet)
        return import_cycles(raw / "color", out_dir, camera=raw / "camera.json", gbuffer_dir=raw / "gbuffer",
                             reference_dir=raw / "reference" if reference_spp > 0 else None,
                             view_layer=view_layer, fps=fps,
                             extra_meta={"blend": str(Path(blend).name), "gbuffer_spp": gbuffer_spp,
                                         "gbuffer_filter": "gaussian 0.01 px", "color_filter": "box 1 px"})
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
