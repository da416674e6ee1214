"""scripts/check_vectorised.py: which '#pragma omp simd' loops GCC's report leaves scalar (the parser;
compiling fused.cpp takes minutes and is the script's own job)."""
from __future__ import annotations

import importlib.util
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def _script():
    spec = importlib.util.spec_from_file_location("check_vectorised", ROOT / "scripts" / "check_vectorised.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


SOURCE = """void f(float* o, const float* a, int n, bool b) {
  #pragma omp simd
  for (int x = 0; x < n; ++x) o[x] = a[x] * 2.f;
  #pragma omp simd
  for (int x = 0; x < n; ++x) {
    const float v = a[x];
    o[x] = b ? v : 0.f;
  }
  #pragma omp simd reduction(+:s)
  for (int x = 0; x < n; ++x)
    s += a[x];
}
"""


def test_scalar_pragmas_names_the_loops_without_a_vectorised_note(tmp_path):
    cv = _script()
    src = tmp_path / "k.cpp"
    src.write_text(SOURCE)
    # GCC's notes: the first loop on its own line (3), the third on its body's line (11); the
    # second has a "missed" note only, and a vectorised note of another file does not count
    report = ("k.cpp:3:27: optimized: loop vectorized using 16 byte vectors\n"
              "k.cpp:5:27: missed: couldn't vectorize loop\n"
              "other.cpp:6:5: optimized: loop vectorized using 16 byte vectors\n"
              "k.cpp:11:7: optimized: loop vectorized using 16 byte vectors\n")
    assert cv.scalar_pragmas(src, report) == [(5, "for (int x = 0; x < n; ++x) {")]
    everything = report + "k.cpp:6:5: optimized: loop vectorized using 16 byte vectors\n"
    assert cv.scalar_pragmas(src, everything) == []
