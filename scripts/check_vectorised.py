#!/usr/bin/env python3
"""List the ``#pragma omp simd`` loops of the fused CPU kernels that the compiler left scalar.

    scripts/check_vectorised.py            # compile fovden/kernels/fused.cpp once (1-2 min), report
    scripts/check_vectorised.py --keep F   # also keep GCC's whole -fopt-info-vec report in F

The pragma asks for a vector loop; it does not guarantee one. GCC 12 silently runs a loop scalar
when, for example, a select's condition is a loop-invariant ``bool`` or ``int``, or the loop was
inlined into a context it cannot analyse ("no vectype for stmt"); session 22 found the
re-modulation of ``composite_finish`` and three loops of ``kernel_combine`` and
``joint_bilateral_up`` that way, 2-3x slower than their vector form (BENCHMARKS.md). The script
compiles ``fused.cpp`` with the flags :mod:`fovden.kernels` uses (``_CFLAGS``, this CPU's
``-march=native``) plus ``-fopt-info-vec-optimized``, and names every pragma whose loop (the
pragma's next 8 lines, up to the next pragma) has no "loop vectorized" note. Exit status 1 when there is one, 0 when
none. Scalar loops without the pragma (tails, per-pixel fix-ups) are not checked.

Needs a C++ compiler and torch's headers (the venv ``make setup`` builds); writes only a temporary
object file.
"""
from __future__ import annotations

import argparse
import re
import subprocess
import sys
import sysconfig
import tempfile
from pathlib import Path

#: The lines after a pragma in which GCC's note for its loop may fall (the ``for`` line, or the
#: body's first statement for a multi-line loop).
REACH = 8


def compile_report(source: Path) -> str:
    """GCC's -fopt-info-vec-optimized notes for ``source``, compiled as fovden.kernels builds it."""
    from torch.utils.cpp_extension import include_paths

    from fovden.kernels import _CFLAGS

    incs = [f"-isystem{p}" for p in include_paths()] + [f"-isystem{sysconfig.get_paths()['include']}"]
    with tempfile.TemporaryDirectory() as tmp:
        cmd = ["c++", "-std=c++20", "-fPIC", "-DTORCH_EXTENSION_NAME=fovden_vec_check",
               "-DTORCH_API_INCLUDE_EXTENSION_H", *incs, *_CFLAGS, "-fopt-info-vec-optimized",
               "-c", str(source), "-o", str(Path(tmp) / "fused.o")]
        res = subprocess.run(cmd, capture_output=True, text=True)
    if res.returncode != 0:
        sys.exit(f"check_vectorised: compiling {source} failed:\n{res.stderr[-2000:]}")
    return res.stderr


def scalar_pragmas(source: Path, report: str) -> list[tuple[int, str]]:
    """(line, loop text) of each ``#pragma omp simd`` in ``source`` without a vectorised loop
    within :data:`REACH` lines below it, by the report's ``file:line:col: optimized: loop
    vectorized`` notes."""
    name = re.escape(source.name)
    done = {int(m.group(1)) for m in re.finditer(rf"{name}:(\d+):\d+: optimized: loop vectorized", report)}
    lines = source.read_text().splitlines()
    pragmas = [i for i, text in enumerate(lines, start=1) if text.strip().startswith("#pragma omp simd")]
    out = []
    for j, i in enumerate(pragmas):
        end = min(i + REACH, pragmas[j + 1] - 1 if j + 1 < len(pragmas) else i + REACH)   # not the next loop's
        if not any(k in done for k in range(i + 1, end + 1)):
            out.append((i + 1, lines[i].strip() if i < len(lines) else ""))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--source", type=Path, default=None,
                    help="the C++ file (default: fovden/kernels/fused.cpp of this checkout)")
    ap.add_argument("--keep", type=Path, default=None, help="write GCC's report to this file too")
    args = ap.parse_args(argv)
    source = args.source or Path(__file__).resolve().parent.parent / "src" / "fovden" / "kernels" / "fused.cpp"
    if not source.is_file():
        sys.exit(f"check_vectorised: {source} not found (pass --source)")
    report = compile_report(source)
    if args.keep:
        args.keep.write_text(report)
    n_pragmas = sum(1 for t in source.read_text().splitlines() if t.strip().startswith("#pragma omp simd"))
    bad = scalar_pragmas(source, report)
    for line, text in bad:
        print(f"{source.name}:{line}: scalar: {text}")
    print(f"{n_pragmas - len(bad)} of {n_pragmas} '#pragma omp simd' loops vectorised")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
