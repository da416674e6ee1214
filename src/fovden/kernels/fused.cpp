// Fused CPU kernels of fovden's per-frame fixed work (issue #6: "fused or compiled graphs where
// they help"). Each replaces a chain of full-resolution PyTorch ops that read and write the whole
// frame several times with one pass over it, threaded with at::parallel_for (PyTorch's own
// thread pool: no second OpenMP runtime competing for the cores).
//
// They compute what the PyTorch reference path computes (fovden.warp.reproject,
// fovden.model.features.linear_features, fovden.pyramid.build_pyramid, the log compression,
// FoveatedDenoiser._composite and _finish), with the same taps, weights and decisions
// (grid_sample's unnormalisation and clipping, the validity tests, torch.lerp's two forms);
// where a different order of the same operations is cheaper (the bilinear blends as lerps with
// FMAs, separable upsampling) it says so, and results agree to float rounding;
// tests/test_fused.py checks every output against the reference path.
//
// Conventions: tensors are float32 (the history state float32 or float16), batch 1. Inputs are
// NCHW contiguous planes; layer results may have any strides. Boxes are (x0, y0, x1, y1), half-open, in the pixels of their layer.
// Feature channel order is fovden.model.channels.FEATURE_CHANNELS:
//   illum.RGB (0-2), normal.XY (3-4), depth.Z (5), history.RGB (6-8), history.valid (9).

#include <torch/extension.h>
#include <ATen/Parallel.h>
#include <c10/util/Half.h>

#if defined(__AVX2__)
#include <immintrin.h>
#endif

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <type_traits>
#include <vector>

namespace {

constexpr int kFeat = 10;   // len(FEATURE_CHANNELS)
constexpr int kRow = 13;    // planar pyramid rows: the 10 features + the demodulation factor RGB
constexpr int kState = 8;   // history state, pixel-interleaved: radiance RGB, depth, normal XYZ, 0

// ------------------------------------------------------------------------------------ prepare

// Everything one full-resolution feature row needs (pointers to NCHW planes).
struct FrameInputs {
  int W = 0, H = 0;
  const float* color[3];
  const float* albedo[3];
  const float* normal[3];
  const float* depth = nullptr;
  const float* motion[2];
  const void* prev = nullptr;    // (H, W, 8): radiance RGB, depth / prev_depth_scale, normal XYZ, unused;
                                 // null = no history
  bool prev_half = false;        // float16 (at::Half) instead of float32 state
  float prev_depth_scale = 1.f;  // the previous frame's depth scale (its state stores depth / it)
  float depth_scale = 1.f;
  float eps = 0.01f;
  float escaped_factor = 1.01f;  // float(1 + eps)
  float depth_tol = 0.1f;
  float normal_cos = 0.8f;
  bool per_scale = true;         // NetworkConfig.demodulate_per_scale: rows keep radiance and d,
                                 // store_row divides at each level; false: divided here, d = 1
  std::vector<float> base_x, base_y;   // grid_sample coordinates of pixel centres (warp._base_grid)
  float step_x = 0.f, step_y = 0.f;    // 2 / W, 2 / H
};

#if defined(__AVX2__)
// In-register 8x8 transpose of r[0..7] (the classic unpack / shuffle / permute2f128 sequence):
// afterwards r[k] holds element k of every input row.
inline void transpose8(__m256 r[8]) {
  const __m256 t0 = _mm256_unpacklo_ps(r[0], r[1]), t1 = _mm256_unpackhi_ps(r[0], r[1]);
  const __m256 t2 = _mm256_unpacklo_ps(r[2], r[3]), t3 = _mm256_unpackhi_ps(r[2], r[3]);
  const __m256 t4 = _mm256_unpacklo_ps(r[4], r[5]), t5 = _mm256_unpackhi_ps(r[4], r[5]);
  const __m256 t6 = _mm256_unpacklo_ps(r[6], r[7]), t7 = _mm256_unpackhi_ps(r[6], r[7]);
  const __m256 u0 = _mm256_shuffle_ps(t0, t2, _MM_SHUFFLE(1, 0, 1, 0));
  const __m256 u1 = _mm256_shuffle_ps(t0, t2, _MM_SHUFFLE(3, 2, 3, 2));
  const __m256 u2 = _mm256_shuffle_ps(t1, t3, _MM_SHUFFLE(1, 0, 1, 0));
  const __m256 u3 = _mm256_shuffle_ps(t1, t3, _MM_SHUFFLE(3, 2, 3, 2));
  const __m256 u4 = _mm256_shuffle_ps(t4, t6, _MM_SHUFFLE(1, 0, 1, 0));
  const __m256 u5 = _mm256_shuffle_ps(t4, t6, _MM_SHUFFLE(3, 2, 3, 2));
  const __m256 u6 = _mm256_shuffle_ps(t5, t7, _MM_SHUFFLE(1, 0, 1, 0));
  const __m256 u7 = _mm256_shuffle_ps(t5, t7, _MM_SHUFFLE(3, 2, 3, 2));
  r[0] = _mm256_permute2f128_ps(u0, u4, 0x20); r[1] = _mm256_permute2f128_ps(u1, u5, 0x20);
  r[2] = _mm256_permute2f128_ps(u2, u6, 0x20); r[3] = _mm256_permute2f128_ps(u3, u7, 0x20);
  r[4] = _mm256_permute2f128_ps(u0, u4, 0x31); r[5] = _mm256_permute2f128_ps(u1, u5, 0x31);
  r[6] = _mm256_permute2f128_ps(u2, u6, 0x31); r[7] = _mm256_permute2f128_ps(u3, u7, 0x31);
}
#endif

// Stores that bypass the cache where the address allows (non-temporal: the frame-sized outputs
// are not read again in this frame, and skipping the read-for-ownership of every written cache
// line saves a third of their memory traffic); call stream_fence() after the last one.
#if defined(__AVX2__)
inline bool aligned32(const void* p) { return (reinterpret_cast<uintptr_t>(p) & 31) == 0; }
inline void store8(float* p, __m256 v, bool nt) { if (nt) _mm256_stream_ps(p, v); else _mm256_storeu_ps(p, v); }
inline void stream_fence() { _mm_sfence(); }
#else
inline void stream_fence() {}
#endif

constexpr float kHalfMax = 65504.f;   // largest finite float16

#if defined(__AVX2__)
inline void store_state8(float* p, __m256 v, bool nt) { store8(p, v, nt); }
inline void store_state8(at::Half* p, __m256 v, bool nt) {   // round to nearest even, as torch's .half()
  const __m128i h = _mm256_cvtps_ph(v, _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC);
  if (nt) _mm_stream_si128(reinterpret_cast<__m128i*>(p), h);
  else _mm_storeu_si128(reinterpret_cast<__m128i*>(p), h);
}
#endif

// One row of outputs: src[0..2] (planar radiance) to the planes dst[0..2], and all 8 channel
// rows of src (null = zeros) interleaved into state[x * 8 + c], with stores that bypass the cache.
// A float16 state saturates at 65504 (radiance, and depth / scale, which src[3] already is).
template <typename T>
inline void write_outputs(const float* const src[8], float* const dst[3], int64_t n, T* state) {
  constexpr bool half = std::is_same<T, at::Half>::value;
  int64_t x = 0;
#if defined(__AVX2__)
  const bool nt_state = half ? (reinterpret_cast<uintptr_t>(state) & 15) == 0 : aligned32(state);
  const bool nt_planes = aligned32(dst[0]) && aligned32(dst[1]) && aligned32(dst[2]);
  const __m256 cap = _mm256_set1_ps(kHalfMax);
  for (; x + 8 <= n; x += 8) {
    __m256 r[8];
    for (int c = 0; c < 8; ++c) r[c] = src[c] ? _mm256_loadu_ps(src[c] + x) : _mm256_setzero_ps();
    for (int c = 0; c < 3; ++c) store8(dst[c] + x, r[c], nt_planes);
    if (half)
      for (int c = 0; c < 4; ++c) r[c] = _mm256_min_ps(r[c], cap);
    transpose8(r);
    for (int k = 0; k < 8; ++k) store_state8(state + (x + k) * 8, r[k], nt_state);
  }
#endif
  for (; x < n; ++x) {
    for (int c = 0; c < 3; ++c) dst[c][x] = src[c][x];
    for (int c = 0; c < 8; ++c) {
      const float v = src[c] ? src[c][x] : 0.f;
      state[x * 8 + c] = static_cast<T>(half && c < 4 ? std::min(v, kHalfMax) : v);
    }
  }
}

// std::max / std::min by value: the same results, but if-convertible (std::max returns a
// reference, which keeps GCC from vectorising loops around it)
template <typename T> inline T vmax(T a, T b) { return a < b ? b : a; }
template <typename T> inline T vmin(T a, T b) { return b < a ? b : a; }

inline float bits_to_float(int32_t i) { float f; std::memcpy(&f, &i, 4); return f; }
inline int32_t float_to_bits(float f) { int32_t i; std::memcpy(&i, &f, 4); return i; }

// ---- vectorisable transcendental functions (the compiler turns their loops into SIMD code)


// log1p(x) for x >= 0: u = 1 + x = m 2^e with m in [sqrt(1/2), sqrt(2)), log(m) by Cephes' logf
// polynomial (Moshier 1989, logf.c, |error| < 1 ulp on that interval), plus the classic correction
// (x - (u - 1)) / u for the rounding of u (Goldberg 1991, Theorem 4). About 1-2 ulp; exact at 0.
inline float log1p_pos(float x) {
  const float u = 1.f + x;
  const int32_t bits = float_to_bits(u);
  int32_t e = ((bits >> 23) & 0xff) - 127;
  float m = bits_to_float((bits & 0x007fffff) | 0x3f800000);   // [1, 2)
  const bool big = m > 1.41421356f;
  m = big ? 0.5f * m : m;
  e = big ? e + 1 : e;
  const float f = m - 1.f, z = f * f, fe = static_cast<float>(e);
  float p = 7.0376836292E-2f;
  p = p * f - 1.1514610310E-1f;
  p = p * f + 1.1676998740E-1f;
  p = p * f - 1.2420140846E-1f;
  p = p * f + 1.4249322787E-1f;
  p = p * f - 1.6668057665E-1f;
  p = p * f + 2.0000714765E-1f;
  p = p * f - 2.4999993993E-1f;
  p = p * f + 3.3333331174E-1f;
  float y = f * z * p;
  y += -2.12194440E-4f * fe;
  y += -0.5f * z;
  float r = f + y;
  r += 0.693359375f * fe;
  r += (x - (u - 1.f)) / u;
  return u == INFINITY ? u : r;
}

// expm1(x) by the reduction of Tang (1992) / fdlibm's expm1: x = k ln2 + r with k = round(x / ln 2)
// and |r| <= ln2 / 2, expm1(r) by its Taylor series to r^8 (truncation < 6e-10 relative), then
// expm1(x) = 2^k expm1(r) + (2^k - 1) in one rounding (an FMA); k = 0 leaves expm1(r) itself, so
// small |x| keeps full relative accuracy. One branch-free path (the earlier version evaluated a
// Taylor and an exp branch for every value). About 1-2 ulp; saturates at -1 and +inf like expm1f.
inline float expm1_(float x) {
  const float xc = vmin(89.f, vmax(x, -88.f));   // exp overflows float from 88.72 on
  // k = round(x / ln 2), by adding 1.5 * 2^23: the integer lands in the low mantissa bits (no
  // float -> int conversion, which keeps GCC from vectorising the loop)
  const float t = xc * 1.44269504088896341f;
  const float shifted = t + 12582912.f;
  const int32_t ki = float_to_bits(shifted) - 0x4B400000;
  const float k = shifted - 12582912.f;
  // r = x - k ln 2 with ln 2 split as Cephes' C1 + C2 (k C1 is exact)
  const float r = std::fma(k, 2.12194440e-4f, std::fma(k, -0.693359375f, xc));
  float q = 1.f / 40320.f;
  q = std::fma(q, r, 1.f / 5040.f);
  q = std::fma(q, r, 1.f / 720.f);
  q = std::fma(q, r, 1.f / 120.f);
  q = std::fma(q, r, 1.f / 24.f);
  q = std::fma(q, r, 1.f / 6.f);
  q = std::fma(q, r, 0.5f);
  const float p = std::fma(r * r, q, r);          // expm1(r)
  // 2^k as two factors so k = 128 (x in (88.38, 89]) still overflows to inf only where exp does
  const int32_t k1 = ki >> 1, k2 = ki - k1;
  const float s1 = bits_to_float((k1 + 127) << 23), s2 = bits_to_float((k2 + 127) << 23);
  const float s = s1 * s2;                          // exact for k in [-127, 127]
  const float y = ki < 128 ? std::fma(s, p, s - 1.f) : (p + 1.f) * s1 * s2 - 1.f;
  return x > 89.f ? INFINITY : y;
}

// Per-thread workspace of one full-resolution row, structure of arrays (SIMD-friendly).
struct RowWork {
  explicit RowWork(int W) : o00(W), dx(W), dy(W), wx(W), wy(W), inb(W), h(7 * static_cast<size_t>(W)) {}
  std::vector<int32_t> o00, dx, dy;       // top-left tap (float offset in the state), +1 column / +1 row (0 off-frame)
  std::vector<float> wx, wy;              // bilinear fractions (east, south)
  std::vector<float> inb;                 // 1 where the previous position is on screen
  std::vector<float> h;                   // (7, W) warped history planes
};

// Bilinear taps of every pixel of row y at its previous position, border padding, as ATen's
// vectorised grid_sampler_2d (GridSamplerKernel.cpp, align_corners=false): unnormalise
// (g + 1) W/2 - 1/2, clip to [0, W-1], taps floor(i), floor(i) + 1 with fractions w, n. The
// blend is written as two lerps, top = a + w (b - a), bottom = c + w (d - c), top + n (bottom -
// top), with FMAs: the same weights as ATen's (1-w)(1-n) a + w(1-n) b + (1-w)n c + wn d, rounded
// differently (tests/test_fused.py), in 6 instead of 7 operations and 2 instead of 4 broadcasts.
// A tap beyond the last row / column points at the clipped one (there w or n is exactly 0).
inline __m256 load8(const float* p) { return _mm256_loadu_ps(p); }
inline __m256 load8(const at::Half* p) { return _mm256_cvtph_ps(_mm_loadu_si128(reinterpret_cast<const __m128i*>(p))); }

template <typename T>
void history_taps(const FrameInputs& in, int y, RowWork& r) {
  const T* prev = static_cast<const T*>(in.prev);
  // software prefetch distance, pixels: 4 KB of history ahead (measured at 1080p on Zen 4: 16, 64,
  // 128, 256 px gave -0.5, -1.2, -1.0, -0.2 ms of a 10 ms prepare; the hardware prefetcher alone
  // leaves the two tap rows' loads stalling)
  constexpr int kAhead = 128;
  const int W = in.W, H = in.H;
  const int64_t row = static_cast<int64_t>(y) * W;
  const float* mx = in.motion[0] + row;
  const float* my = in.motion[1] + row;
  const float by = in.base_y[y];
  const float half_w = static_cast<float>(W) / 2, half_h = static_cast<float>(H) / 2;
  const float max_x = static_cast<float>(W - 1), max_y = static_cast<float>(H - 1);
  #pragma omp simd
  for (int x = 0; x < W; ++x) {
    const float gx = in.base_x[x] + mx[x] * in.step_x;   // warp._sample_grid
    const float gy = by + my[x] * in.step_y;
    r.inb[x] = ((std::fabs(gx) <= 1.f) & (std::fabs(gy) <= 1.f)) ? 1.f : 0.f;
    float ix = (gx + 1.f) * half_w - 0.5f;
    float iy = (gy + 1.f) * half_h - 0.5f;
    ix = vmin(max_x, vmax(ix, 0.f));
    iy = vmin(max_y, vmax(iy, 0.f));
    // floor of ix, iy in [0, 2^22) without float -> int conversion (see expm1_): round to an
    // integer in the low mantissa bits, step back one where that rounded up
    const float rx = ix + 12582912.f, ry = iy + 12582912.f;
    const float fx = rx - 12582912.f, fy = ry - 12582912.f;
    const bool upx = fx > ix, upy = fy > iy;
    const int32_t x0 = float_to_bits(rx) - 0x4B400000 - (upx ? 1 : 0);
    const int32_t y0 = float_to_bits(ry) - 0x4B400000 - (upy ? 1 : 0);
    const float xw = upx ? fx - 1.f : fx, yn = upy ? fy - 1.f : fy;
    r.wx[x] = ix - xw;
    r.wy[x] = iy - yn;
    r.o00[x] = (y0 * W + x0) * kState;
    r.dx[x] = x0 + 1 < W ? kState : 0;
    r.dy[x] = y0 + 1 < H ? W * kState : 0;
  }
  // the history is pixel-interleaved (8 values a pixel): each tap is one contiguous load of all
  // channels instead of 7 gathers from 7 planes (float16: one 16-byte load and a conversion)
  float* hp[7];
  for (int c = 0; c < 7; ++c) hp[c] = r.h.data() + static_cast<int64_t>(c) * W;
  int x = 0;
#if defined(__AVX2__) && defined(__FMA__)
  // 8 pixels at a time: one 8-channel bilinear blend per pixel, then a transpose to the planes
  for (; x + 8 <= W; x += 8) {
    __m256 acc[8];
    for (int k = 0; k < 8; ++k) {
      const int j = x + k;
      if (j + kAhead < W) {   // both rows of the taps kAhead pixels on: one cache line per 2 pixels
        const T* q = prev + r.o00[j + kAhead];
        _mm_prefetch(reinterpret_cast<const char*>(q), _MM_HINT_T0);
        _mm_prefetch(reinterpret_cast<const char*>(q + r.dy[j + kAhead]), _MM_HINT_T0);
      }
      const T* p00 = prev + r.o00[j];
      const T* p10 = p00 + r.dy[j];
      const __m256 a = load8(p00), b = load8(p00 + r.dx[j]);
      const __m256 c = load8(p10), d = load8(p10 + r.dx[j]);
      const __m256 w = _mm256_set1_ps(r.wx[j]);
      const __m256 top = _mm256_fmadd_ps(w, _mm256_sub_ps(b, a), a);
      const __m256 bottom = _mm256_fmadd_ps(w, _mm256_sub_ps(d, c), c);
      acc[k] = _mm256_fmadd_ps(_mm256_set1_ps(r.wy[j]), _mm256_sub_ps(bottom, top), top);
    }
    transpose8(acc);
    for (int c = 0; c < 7; ++c) _mm256_storeu_ps(hp[c] + x, acc[c]);
  }
#endif
  for (; x < W; ++x) {   // the same operations, one pixel at a time
    const T* p00 = prev + r.o00[x];
    const T* p01 = p00 + r.dx[x];
    const T* p10 = p00 + r.dy[x];
    const T* p11 = p10 + r.dx[x];
    const float w = r.wx[x], n = r.wy[x];
    for (int c = 0; c < 7; ++c) {
      const float a = static_cast<float>(p00[c]), b = static_cast<float>(p01[c]);
      const float cc = static_cast<float>(p10[c]), d = static_cast<float>(p11[c]);
      const float top = std::fma(w, b - a, a);
      const float bottom = std::fma(w, d - cc, cc);
      hp[c][x] = std::fma(n, bottom - top, top);
    }
  }
}

// One row of linear full-resolution features: dst is (13, W), planar (channel c at dst + c W):
// the 10 features, illumination and history as radiance, then the demodulation factor d in
// 10-12 (per-scale demodulation: store_row divides by d averaged to its level); with
// in.per_scale false, illumination and history are divided here and d is 1 (x / 1 = x exactly).
// PerScale is a template parameter: with a run-time flag GCC no longer vectorises the pixel loop
// (measured: corner prepare 9.4 -> 17.0 ms).
template <bool PerScale>
void feature_row_impl(const FrameInputs& in, int y, RowWork& r, float* dst) {
  const int W = in.W;
  const int64_t row = static_cast<int64_t>(y) * W;
  if (in.prev != nullptr) {
    if (in.prev_half) history_taps<at::Half>(in, y, r);
    else history_taps<float>(in, y, r);
  } else {   // first frame: zero history, nothing valid (what the reference path feeds)
    std::fill(r.h.begin(), r.h.end(), 0.f);
    std::fill(r.inb.begin(), r.inb.end(), 0.f);
  }
  const float* hs[7];
  for (int c = 0; c < 7; ++c) hs[c] = r.h.data() + static_cast<int64_t>(c) * W;
  const float *col0 = in.color[0] + row, *col1 = in.color[1] + row, *col2 = in.color[2] + row;
  const float *alb0 = in.albedo[0] + row, *alb1 = in.albedo[1] + row, *alb2 = in.albedo[2] + row;
  const float *n0 = in.normal[0] + row, *n1 = in.normal[1] + row, *n2 = in.normal[2] + row;
  const float* dep = in.depth + row;
  float* f[kRow];
  for (int c = 0; c < kRow; ++c) f[c] = dst + static_cast<int64_t>(c) * W;
  constexpr bool per_scale = PerScale;
  #pragma omp simd
  for (int x = 0; x < W; ++x) {
    const float depth = dep[x];
    const bool escaped = depth <= 0.f;
    // features.demodulation_factor: albedo + eps, 1 + eps where the ray escaped
    const float d0 = escaped ? in.escaped_factor : alb0[x] + in.eps;
    const float d1 = escaped ? in.escaped_factor : alb1[x] + in.eps;
    const float d2 = escaped ? in.escaped_factor : alb2[x] + in.eps;
    f[0][x] = per_scale ? col0[x] : col0[x] / d0;
    f[1][x] = per_scale ? col1[x] : col1[x] / d1;
    f[2][x] = per_scale ? col2[x] : col2[x] / d2;
    f[3][x] = n0[x];
    f[4][x] = n1[x];
    f[5][x] = depth / in.depth_scale;
    // warp._geometry_valid, then the on-screen test
    const float wd = hs[3][x] * in.prev_depth_scale;   // the state keeps depth / its frame's scale
    const bool prev_escaped = wd <= 0.f;
    const bool depth_ok = std::fabs(wd - depth) < in.depth_tol * depth;
    const float dot = hs[4][x] * n0[x] + hs[5][x] * n1[x] + hs[6][x] * n2[x];
    const bool surface_ok = !escaped & !prev_escaped & depth_ok & (dot > in.normal_cos);
    const bool ok = (surface_ok | (escaped & prev_escaped)) & (r.inb[x] != 0.f);
    f[6][x] = per_scale ? hs[0][x] : hs[0][x] / d0;
    f[7][x] = per_scale ? hs[1][x] : hs[1][x] / d1;
    f[8][x] = per_scale ? hs[2][x] : hs[2][x] / d2;
    f[9][x] = ok ? 1.f : 0.f;
    f[10][x] = per_scale ? d0 : 1.f;
    f[11][x] = per_scale ? d1 : 1.f;
    f[12][x] = per_scale ? d2 : 1.f;
  }
}

void feature_row(const FrameInputs& in, int y, RowWork& r, float* dst) {
  if (in.per_scale) feature_row_impl<true>(in, y, r, dst);
  else feature_row_impl<false>(in, y, r, dst);
}

// One output level of the pyramid: its size, the box written out and where.
struct LevelOut {
  int W = 0, H = 0;
  int x0 = 0, y0 = 0, x1 = 0, y1 = 0;   // empty when x1 <= x0
  float* data = nullptr;                // (y1 - y0, x1 - x0, 10), contiguous
  bool compress = true;
};

// Per-thread row buffers: two child rows per level above 1, planar.
struct Scratch {
  explicit Scratch(int W) : work(W), tmp(static_cast<size_t>(W) * kFeat) {}
  RowWork work;
  std::vector<std::vector<float>> rows[2];   // (13, W_k) planar rows of every level below the top
  std::vector<float> tmp;                    // store_row's demodulated (and compressed) channels
};

// Row y of level L from a planar row src (13, L.W) into its output box, pixel-major (x, 10) as
// the UNets read it (channels-last): illumination and history divided by the level's d
// (features.demodulate), then log1p(max(x, 0)) on them (features.compress).
// tmp: scratch of at least 10 (x1 - x0) floats.
inline void store_row(const LevelOut& L, int y, const float* src, float* tmp) {
  if (y < L.y0 || y >= L.y1 || L.x1 <= L.x0) return;
  const int64_t npx = L.x1 - L.x0;
  float* dst = L.data + static_cast<int64_t>(y - L.y0) * npx * kFeat;
  const float* ch[kFeat];
  for (int c = 0; c < kFeat; ++c) {
    const float* s = src + static_cast<int64_t>(c) * L.W + L.x0;
    const bool illum_channel = c < 3 || (c >= 6 && c < 9);
    if (!illum_channel) { ch[c] = s; continue; }
    const float* dv = src + static_cast<int64_t>(10 + (c < 3 ? c : c - 6)) * L.W + L.x0;
    float* q = tmp + c * npx;
    if (L.compress) {
      #pragma omp simd
      for (int64_t p = 0; p < npx; ++p) q[p] = log1p_pos(vmax(s[p] / dv[p], 0.f));
    } else {
      #pragma omp simd
      for (int64_t p = 0; p < npx; ++p) q[p] = s[p] / dv[p];
    }
    ch[c] = q;
  }
  int64_t p = 0;
#if defined(__AVX2__)
  for (; p + 8 <= npx; p += 8) {   // channels 0-7 of 8 pixels by a transpose, 8 and 9 one by one
    __m256 r[8];
    for (int c = 0; c < 8; ++c) r[c] = _mm256_loadu_ps(ch[c] + p);
    transpose8(r);
    for (int k = 0; k < 8; ++k) {
      float* o = dst + (p + k) * kFeat;
      _mm256_storeu_ps(o, r[k]);
      o[8] = ch[8][p + k];
      o[9] = ch[9][p + k];
    }
  }
#endif
  for (; p < npx; ++p)
    for (int c = 0; c < kFeat; ++c) dst[p * kFeat + c] = ch[c][p];
}

// Row y of level k (0-based) into dst (13, W_k), planar, computing the rows below it recursively.
// Level k+1 pixel = mean of the 2x2 block (2x, 2y) .. (2x+1, 2y+1) of level k, the last row /
// column replicated when level k's size is odd (pyramid.downsample2x).
void level_row(const FrameInputs& in, const std::vector<LevelOut>& levels, Scratch& scratch,
               int k, int y, float* dst, bool store) {
  if (k == 0) {
    feature_row(in, y, scratch.work, dst);
  } else {
    const LevelOut& fine = levels[k - 1];
    float* a = scratch.rows[0][k - 1].data();
    float* b = scratch.rows[1][k - 1].data();
    const int ya = 2 * y, yb = vmin(2 * y + 1, fine.H - 1);
    level_row(in, levels, scratch, k - 1, ya, a, true);
    if (yb != ya) level_row(in, levels, scratch, k - 1, yb, b, 2 * y + 1 < fine.H);
    else b = a;
    const int Wk = levels[k].W, Wf = fine.W, pairs = Wf / 2;   // x < pairs: both columns inside
    for (int c = 0; c < kRow; ++c) {
      const float* ac = a + static_cast<int64_t>(c) * Wf;
      const float* bc = b + static_cast<int64_t>(c) * Wf;
      float* o = dst + static_cast<int64_t>(c) * Wk;
      // upsample_bilinear2d at exactly half size: 0.5 * (0.5 a0 + 0.5 a1) + 0.5 * (0.5 b0 + 0.5 b1)
      #pragma omp simd
      for (int x = 0; x < pairs; ++x)
        o[x] = 0.5f * (0.5f * ac[2 * x] + 0.5f * ac[2 * x + 1]) + 0.5f * (0.5f * bc[2 * x] + 0.5f * bc[2 * x + 1]);
      for (int x = pairs; x < Wk; ++x)   // odd width: the last column pairs with itself
        o[x] = 0.5f * (0.5f * ac[2 * x] + 0.5f * ac[2 * x]) + 0.5f * (0.5f * bc[2 * x] + 0.5f * bc[2 * x]);
    }
  }
  if (store) store_row(levels[k], y, dst, scratch.tmp.data());
}

void check_plane(const torch::Tensor& t, const char* name, int64_t c, int64_t h, int64_t w) {
  TORCH_CHECK(t.dtype() == torch::kFloat32, name, " must be float32");
  TORCH_CHECK(t.dim() == 4 && t.size(0) == 1 && t.size(1) == c && t.size(2) == h && t.size(3) == w,
              name, " must be (1, ", c, ", ", h, ", ", w, "), got ", t.sizes());
  TORCH_CHECK(t.is_contiguous(), name, " must be contiguous NCHW");
}

// The pixel-interleaved history state: contiguous float32 or float16 (1, H, W, 8). Returns
// whether it is float16.
bool check_state(const torch::Tensor& t, const char* name, int64_t h, int64_t w) {
  TORCH_CHECK((t.dtype() == torch::kFloat32 || t.dtype() == torch::kFloat16) && t.dim() == 4 && t.size(0) == 1
              && t.size(1) == h && t.size(2) == w && t.size(3) == kState && t.is_contiguous(),
              name, " must be a contiguous float32 or float16 (1, ", h, ", ", w, ", ", kState, ") state, got ",
              t.dtype(), " ", t.sizes());
  return t.dtype() == torch::kFloat16;
}

}  // namespace

// Warp the history, test validity, build the linear features and their pyramid, log-compress,
// and write each level's box as a contiguous (1, h, w, 10) tensor, in one pass over the frame.
// prev: the state composite_finish wrote for the previous frame (float32 or float16), whose depth
// channel is that frame's depth / prev_depth_scale. per_scale: level k's illumination and history
// are divided by the demodulation factor averaged to level k (NetworkConfig.demodulate_per_scale);
// false: by the full-resolution factor before averaging (the legacy features).
//
// boxes[k] = (x0, y0, x1, y1) of level k+1 in its pixels; an empty box (x1 <= x0) writes nothing
// (the result is then a (1, 0, 0, 10) tensor). Returns one tensor per level.
std::vector<torch::Tensor> prepare(torch::Tensor color, torch::Tensor albedo, torch::Tensor normal,
                                   torch::Tensor depth, torch::Tensor motion, c10::optional<torch::Tensor> prev,
                                   double prev_depth_scale,
                                   double depth_scale, double eps, double depth_tol, double normal_cos,
                                   std::vector<std::vector<int64_t>> boxes, bool compress, bool per_scale) {
  const int64_t H = color.size(2), W = color.size(3);
  check_plane(color, "color", 3, H, W);
  check_plane(albedo, "albedo", 3, H, W);
  check_plane(normal, "normal", 3, H, W);
  check_plane(depth, "depth", 1, H, W);
  check_plane(motion, "motion", 2, H, W);
  TORCH_CHECK(!boxes.empty(), "prepare needs at least one level");

  FrameInputs in;
  in.W = static_cast<int>(W);
  in.H = static_cast<int>(H);
  const int64_t plane = H * W;
  for (int c = 0; c < 3; ++c) {
    in.color[c] = color.data_ptr<float>() + c * plane;
    in.albedo[c] = albedo.data_ptr<float>() + c * plane;
    in.normal[c] = normal.data_ptr<float>() + c * plane;
  }
  in.depth = depth.data_ptr<float>();
  in.motion[0] = motion.data_ptr<float>();
  in.motion[1] = motion.data_ptr<float>() + plane;
  if (prev.has_value() && prev->defined()) {
    in.prev_half = check_state(*prev, "history", H, W);
    in.prev = prev->data_ptr();
    in.prev_depth_scale = static_cast<float>(prev_depth_scale);
  }
  in.depth_scale = static_cast<float>(depth_scale);
  in.eps = static_cast<float>(eps);
  in.escaped_factor = static_cast<float>(1.0 + eps);
  in.depth_tol = static_cast<float>(depth_tol);
  in.normal_cos = static_cast<float>(normal_cos);
  in.per_scale = per_scale;
  // warp._base_grid: (arange + 0.5) * (2 / size) - 1, in float32
  in.step_x = static_cast<float>(2.0 / W);
  in.step_y = static_cast<float>(2.0 / H);
  in.base_x.resize(W);
  in.base_y.resize(H);
  for (int64_t x = 0; x < W; ++x) in.base_x[x] = (static_cast<float>(x) + 0.5f) * in.step_x - 1.f;
  for (int64_t y = 0; y < H; ++y) in.base_y[y] = (static_cast<float>(y) + 0.5f) * in.step_y - 1.f;

  const int n = static_cast<int>(boxes.size());
  std::vector<LevelOut> levels(n);
  std::vector<torch::Tensor> outputs;
  int64_t h = H, w = W;
  for (int k = 0; k < n; ++k) {
    LevelOut& L = levels[k];
    L.W = static_cast<int>(w);
    L.H = static_cast<int>(h);
    L.compress = compress;
    const auto& b = boxes[k];
    TORCH_CHECK(b.size() == 4, "box of level ", k + 1, " must be (x0, y0, x1, y1)");
    if (b[2] > b[0] && b[3] > b[1]) {
      TORCH_CHECK(b[0] >= 0 && b[1] >= 0 && b[2] <= w && b[3] <= h,
                  "box of level ", k + 1, " lies outside the ", w, "x", h, " level");
      L.x0 = static_cast<int>(b[0]); L.y0 = static_cast<int>(b[1]);
      L.x1 = static_cast<int>(b[2]); L.y1 = static_cast<int>(b[3]);
      outputs.push_back(torch::empty({1, b[3] - b[1], b[2] - b[0], kFeat}, color.options()));
      L.data = outputs.back().data_ptr<float>();
    } else {
      outputs.push_back(torch::empty({1, 0, 0, kFeat}, color.options()));
    }
    h = (h + 1) / 2;
    w = (w + 1) / 2;
  }

  const int top = n - 1;
  at::parallel_for(0, levels[top].H, 1, [&](int64_t begin, int64_t end) {
    Scratch scratch(in.W);
    for (int s = 0; s < 2; ++s) {
      scratch.rows[s].resize(n);
      for (int k = 0; k < n; ++k) scratch.rows[s][k].resize(static_cast<size_t>(levels[k].W) * kRow);
    }
    std::vector<float> row(static_cast<size_t>(levels[top].W) * kRow);
    for (int64_t y = begin; y < end; ++y) level_row(in, levels, scratch, top, static_cast<int>(y), row.data(), true);
  });
  return outputs;
}

// --------------------------------------------------------------------------------- composite

namespace {

// One layer's denoised log-illumination over its box, and how it blends in.
struct Layer {
  const float* data = nullptr;
  int64_t sc = 0, sy = 0, sx = 0;   // strides of (C, H, W)
  int h = 0, w = 0;                 // size of the box it covers (layer pixels)
  int bx0 = 0, by0 = 0;             // box origin, layer pixels
  int scale = 1;                    // frame pixels per layer pixel
  float inv_scale = 1.f;            // float(1 / scale)
  int rx0 = 0, ry0 = 0, rx1 = 0, ry1 = 0;   // frame region where its weight may be nonzero
  double r = 0, b = 0;              // radius and band (frame pixels) of the smoothstep weight
};

// Bilinear upsampling of a layer by its integer scale, relative to the layer's box: ATen's
// upsample_bilinear2d (align_corners=false, scale given), source index max(0, (dst + 0.5) / s
// - 0.5), the second tap clamped to the box. One axis's taps, for frame coordinates from `from`:
struct Taps {
  std::vector<int32_t> off, step;   // first tap's element offset, offset to the second tap (0 at the edge)
  std::vector<float> l0, l1;        // their weights
  // column taps only (stride 1), see column_blocks: per 8 outputs the first source index, and
  // per output both taps relative to it; in_reach: every block's taps lie within 8 sources
  std::vector<int32_t> block_base, rel0, rel1;
  bool in_reach = false;
};

Taps axis_taps(int from, int to, int origin, int scale, float inv_scale, int size, int64_t stride) {
  Taps t;
  const int n = vmax(0, to - from);
  t.off.resize(n); t.step.resize(n); t.l0.resize(n); t.l1.resize(n);
  for (int j = 0; j < n; ++j) {
    const int d = from + j - origin * scale;
    const float src = scale == 1 ? static_cast<float>(d)
                                 : vmax(inv_scale * (static_cast<float>(d) + 0.5f) - 0.5f, 0.f);
    const int i0 = static_cast<int>(src);
    const float l1 = src - static_cast<float>(i0);
    t.off[j] = static_cast<int32_t>(i0 * stride);
    t.step[j] = i0 < size - 1 ? static_cast<int32_t>(stride) : 0;
    t.l1[j] = l1;
    t.l0[j] = 1.f - l1;
  }
  return t;
}

// Column taps in blocks of 8 outputs for in-register gathers (vpermps): an integer scale >= 2
// reaches at most 5 consecutive source values per 8 outputs; at scale 1 the second tap has
// weight 0 and is replaced by the first (the same value for finite inputs).
void column_blocks(Taps& t) {
  const int n = static_cast<int>(t.off.size());
  t.block_base.assign((n + 7) / 8, 0);
  t.rel0.assign(n, 0);
  t.rel1.assign(n, 0);
  t.in_reach = true;
  for (int j0 = 0; j0 < n; j0 += 8) {
    const int base = t.off[j0];
    t.block_base[j0 / 8] = base;
    for (int j = j0; j < vmin(n, j0 + 8); ++j) {
      const int second = t.l1[j] == 0.f ? t.off[j] : t.off[j] + t.step[j];
      t.rel0[j] = t.off[j] - base;
      t.rel1[j] = second - base;
      t.in_reach = t.in_reach && t.rel0[j] >= 0 && t.rel1[j] >= 0 && t.rel0[j] < 8 && t.rel1[j] < 8;
    }
  }
}

// The upsampling is separable and done in that order: first the two source rows under frame row
// `row_index` are blended, over the layer's whole (small) width, into tmp (3, L.w); then each
// frame column interpolates tmp (l0 t[i] + l1 t[i + 1]). Same taps and weights as ATen, the
// products in another order: (h0 a + h1 c) l0 + (h0 b + h1 d) l1 instead of ATen's
// h0 (l0 a + l1 b) + h1 (l0 c + l1 d) - a rounding difference only (tests/test_fused.py), for
// 3 instead of 9 operations and 2 instead of 4 loads per output value.
inline void blend_rows(const Layer& L, const Taps& rows, int row_index, float* tmp) {
  const float h0 = rows.l0[row_index], h1 = rows.l1[row_index];
  for (int c = 0; c < 3; ++c) {
    const float* a = L.data + c * L.sc + rows.off[row_index];
    const float* b = a + rows.step[row_index];
    float* t = tmp + static_cast<int64_t>(c) * L.w;
    const int64_t sx = L.sx;
    #pragma omp simd
    for (int i = 0; i < L.w; ++i) t[i] = h0 * a[i * sx] + h1 * b[i * sx];
  }
}

// Columns of one blended channel row t (see blend_rows) into out[0..n), n = cols' length. t must
// be readable 8 values past its end (the in-register gather loads 8 sources a block).
inline void upsample_cols(const Taps& cols, const float* t, float* out) {
  const int n = static_cast<int>(cols.off.size());
  int j = 0;
#if defined(__AVX2__)
  if (cols.in_reach) {
    for (; j + 8 <= n; j += 8) {
      const __m256 src = _mm256_loadu_ps(t + cols.block_base[j / 8]);
      const __m256 a = _mm256_permutevar8x32_ps(src, _mm256_loadu_si256(reinterpret_cast<const __m256i*>(cols.rel0.data() + j)));
      const __m256 b = _mm256_permutevar8x32_ps(src, _mm256_loadu_si256(reinterpret_cast<const __m256i*>(cols.rel1.data() + j)));
      _mm256_storeu_ps(out + j, _mm256_add_ps(_mm256_mul_ps(_mm256_loadu_ps(cols.l0.data() + j), a),
                                              _mm256_mul_ps(_mm256_loadu_ps(cols.l1.data() + j), b)));
    }
  }
#endif
  #pragma omp simd
  for (int k = j; k < n; ++k) out[k] = cols.l0[k] * t[cols.off[k]] + cols.l1[k] * t[cols.off[k] + cols.step[k]];
}

// foveation.FoveationLayout.weight: 1 - smoothstep(r - b, r, |p + 0.5 - gaze|), in float32.
inline float layer_weight(const Layer& L, float dxg, float dyg) {
  const float d = std::sqrt(dyg * dyg + dxg * dxg);
  const double e0 = L.r - L.b, e1 = L.r;
  float s;
  if (e1 <= e0) {
    s = d >= static_cast<float>(e1) ? 1.f : 0.f;
  } else {
    float t = (d - static_cast<float>(e0)) / static_cast<float>(e1 - e0);
    t = vmin(1.f, vmax(t, 0.f));
    s = t * t * (3.f - 2.f * t);
  }
  return 1.f - s;
}

// torch.lerp(start, end, weight) for float (ATen's lerp: two forms for accuracy at both ends).
inline float aten_lerp(float start, float end, float weight) {
  return std::fabs(weight) < 0.5f ? start + weight * (end - start) : end - (end - start) * (1.f - weight);
}

Layer make_layer(const torch::Tensor& t, const std::vector<int64_t>& box, int64_t scale,
                 const std::vector<int64_t>& region, double r, double b) {
  TORCH_CHECK(t.dtype() == torch::kFloat32 && t.dim() == 4 && t.size(0) == 1 && t.size(1) == 3,
              "layer result must be float32 (1, 3, h, w), got ", t.sizes());
  TORCH_CHECK(box.size() == 4 && region.size() == 4, "boxes must be (x0, y0, x1, y1)");
  Layer L;
  L.data = t.data_ptr<float>();
  L.sc = t.stride(1); L.sy = t.stride(2); L.sx = t.stride(3);
  L.h = static_cast<int>(t.size(2)); L.w = static_cast<int>(t.size(3));
  TORCH_CHECK(box[2] - box[0] == L.w && box[3] - box[1] == L.h, "layer result does not match its box");
  L.bx0 = static_cast<int>(box[0]); L.by0 = static_cast<int>(box[1]);
  L.scale = static_cast<int>(scale);
  L.inv_scale = static_cast<float>(1.0 / static_cast<double>(scale));
  L.rx0 = static_cast<int>(region[0]); L.ry0 = static_cast<int>(region[1]);
  L.rx1 = static_cast<int>(region[2]); L.ry1 = static_cast<int>(region[3]);
  L.r = r; L.b = b;
  return L;
}

}  // namespace

// Composite the layers coarse to fine in log-illumination, invert the compression, re-modulate,
// and write the packed history state, in one pass (FoveatedDenoiser._composite + _finish).
//
// base: the coarsest layer (whole, scale base_scale); finer[j] = (result, box, scale, region, r,
// b) from coarse to fine. radiance (1, 3, H, W) receives max(expm1(composite), 0) * d (d =
// albedo + eps, 1 + eps where the ray escaped); state (1, H, W, 8), float32 or float16, the next
// frame's history: that radiance, depth * (1 / depth_scale), normal, 0 per pixel (float16
// saturating at 65504).
void composite_finish(torch::Tensor radiance, torch::Tensor state, torch::Tensor base, int64_t base_scale,
                      std::vector<torch::Tensor> finer, std::vector<std::vector<int64_t>> boxes,
                      std::vector<int64_t> scales, std::vector<std::vector<int64_t>> regions,
                      std::vector<double> radii, std::vector<double> bands, double gaze_x, double gaze_y,
                      torch::Tensor albedo, torch::Tensor normal, torch::Tensor depth, double eps,
                      double depth_scale) {
  const int64_t H = radiance.size(2), W = radiance.size(3);
  check_plane(radiance, "radiance", 3, H, W);
  const bool half_state = check_state(state, "state", H, W);
  check_plane(albedo, "albedo", 3, H, W);
  check_plane(normal, "normal", 3, H, W);
  check_plane(depth, "depth", 1, H, W);
  TORCH_CHECK(finer.size() == boxes.size() && finer.size() == scales.size() && finer.size() == regions.size()
              && finer.size() == radii.size() && finer.size() == bands.size(), "composite: layer lists differ in length");
  const Layer B = make_layer(base, {0, 0, base.size(3), base.size(2)}, base_scale, {0, 0, W, H}, 0, 0);
  std::vector<Layer> layers;
  for (size_t j = 0; j < finer.size(); ++j)
    layers.push_back(make_layer(finer[j], boxes[j], scales[j], regions[j], radii[j], bands[j]));
  const float gx = static_cast<float>(gaze_x), gy = static_cast<float>(gaze_y);
  const float e = static_cast<float>(eps), esc = static_cast<float>(1.0 + eps);
  // tap tables: base over the whole frame, finer layers over their regions; columns index a
  // blended row (stride 1), rows the layer itself
  Taps bcols = axis_taps(0, static_cast<int>(W), 0, B.scale, B.inv_scale, B.w, 1);
  column_blocks(bcols);
  const Taps brows = axis_taps(0, static_cast<int>(H), 0, B.scale, B.inv_scale, B.h, B.sy);
  std::vector<Taps> lcols, lrows;
  int widest = B.w;
  for (const Layer& L : layers) {
    lcols.push_back(axis_taps(L.rx0, L.rx1, L.bx0, L.scale, L.inv_scale, L.w, 1));
    column_blocks(lcols.back());
    lrows.push_back(axis_taps(L.ry0, L.ry1, L.by0, L.scale, L.inv_scale, L.h, L.sy));
    widest = vmax(widest, L.w);
  }
  float* out = radiance.data_ptr<float>();
  void* st = state.data_ptr();
  const float inv_depth_scale = static_cast<float>(1.0 / depth_scale);
  const float* alb = albedo.data_ptr<float>();
  const float* nrm = normal.data_ptr<float>();
  const float* dep = depth.data_ptr<float>();
  const int64_t plane = H * W;
  at::parallel_for(0, H, 4, [&](int64_t begin, int64_t end) {
    std::vector<float> v(3 * static_cast<size_t>(W));   // (3, W) log-illumination, then radiance, of one row
    std::vector<float> tmp(3 * static_cast<size_t>(widest) + 8);   // + 8: upsample_cols' block loads
    std::vector<float> u(static_cast<size_t>(W)), wgt(static_cast<size_t>(W)), dq(static_cast<size_t>(W));
    for (int64_t y = begin; y < end; ++y) {
      blend_rows(B, brows, static_cast<int>(y), tmp.data());
      for (int c = 0; c < 3; ++c) upsample_cols(bcols, tmp.data() + c * B.w, v.data() + c * W);
      const float dyg = static_cast<float>(y) + 0.5f - gy;
      for (size_t j = 0; j < layers.size(); ++j) {
        const Layer& L = layers[j];
        if (y < L.ry0 || y >= L.ry1) continue;
        const int n = L.rx1 - L.rx0;
        #pragma omp simd
        for (int k = 0; k < n; ++k) wgt[k] = layer_weight(L, static_cast<float>(L.rx0 + k) + 0.5f - gx, dyg);
        blend_rows(L, lrows[j], static_cast<int>(y - L.ry0), tmp.data());
        for (int c = 0; c < 3; ++c) {
          upsample_cols(lcols[j], tmp.data() + c * L.w, u.data());
          float* vc = v.data() + c * W + L.rx0;
          #pragma omp simd
          for (int k = 0; k < n; ++k) vc[k] = aten_lerp(vc[k], u[k], wgt[k]);
        }
      }
      const int64_t row = y * W;
      const float* dr = dep + row;
      for (int c = 0; c < 3; ++c) {   // max(expm1(.), 0) * d, in place
        const float* a = alb + c * plane + row;
        float* vc = v.data() + c * W;
        #pragma omp simd
        for (int64_t x = 0; x < W; ++x) {
          const float ax = a[x];   // loaded unconditionally so the select is if-convertible
          const float d = dr[x] <= 0.f ? esc : ax + e;
          vc[x] = vmax(expm1_(vc[x]), 0.f) * d;
        }
      }
      // the radiance planes and the next frame's history, pixel-interleaved
      #pragma omp simd
      for (int64_t x = 0; x < W; ++x) dq[x] = dr[x] * inv_depth_scale;   // the state keeps depth / scale
      const float* const planes[kState] = {v.data(), v.data() + W, v.data() + 2 * W, dq.data(),
                                           nrm + row, nrm + plane + row, nrm + 2 * plane + row, nullptr};
      float* const outs[3] = {out + row, out + plane + row, out + 2 * plane + row};
      if (half_state) write_outputs(planes, outs, W, static_cast<at::Half*>(st) + row * kState);
      else write_outputs(planes, outs, W, static_cast<float*>(st) + row * kState);
    }
    stream_fence();
  });
}

// features.frame_depth_scale in one pass: the mean view depth of the pixels that hit (depth > 0),
// 1 where none did. Float sums over blocks of 1024 pixels (8-wide AVX2 lanes, as torch's own
// float reduction), added up in double; agrees with the reference to float rounding.
// depth: (1, 1, H, W) contiguous float32.
double depth_scale(torch::Tensor depth) {
  TORCH_CHECK(depth.dtype() == torch::kFloat32 && depth.dim() == 4 && depth.size(0) == 1 && depth.size(1) == 1
              && depth.is_contiguous(), "depth must be a contiguous float32 (1, 1, H, W) tensor, got ", depth.sizes());
  const float* d = depth.data_ptr<float>();
  const int64_t n = depth.numel(), block = 1024, chunk = 64 * block;
  const int64_t chunks = (n + chunk - 1) / chunk;
  std::vector<double> sums(static_cast<size_t>(chunks), 0.0), counts(static_cast<size_t>(chunks), 0.0);
  at::parallel_for(0, chunks, 1, [&](int64_t begin, int64_t end) {
    for (int64_t k = begin; k < end; ++k) {
      double total = 0.0, count = 0.0;
      for (int64_t i0 = k * chunk; i0 < vmin(n, (k + 1) * chunk); i0 += block) {
        const int64_t i1 = vmin(n, i0 + block);
        float s = 0.f, c = 0.f;
        int64_t i = i0;
#if defined(__AVX2__)
        const __m256 zero = _mm256_setzero_ps(), one = _mm256_set1_ps(1.f);
        __m256 s0 = zero, s1 = zero, c0 = zero, c1 = zero;
        for (; i + 16 <= i1; i += 16) {
          const __m256 v0 = _mm256_loadu_ps(d + i), v1 = _mm256_loadu_ps(d + i + 8);
          const __m256 h0 = _mm256_cmp_ps(v0, zero, _CMP_GT_OQ), h1 = _mm256_cmp_ps(v1, zero, _CMP_GT_OQ);
          s0 = _mm256_add_ps(s0, _mm256_and_ps(h0, v0));
          s1 = _mm256_add_ps(s1, _mm256_and_ps(h1, v1));
          c0 = _mm256_add_ps(c0, _mm256_and_ps(h0, one));
          c1 = _mm256_add_ps(c1, _mm256_and_ps(h1, one));
        }
        alignas(32) float ls[8], lc[8];
        _mm256_store_ps(ls, _mm256_add_ps(s0, s1));
        _mm256_store_ps(lc, _mm256_add_ps(c0, c1));
        for (int l = 0; l < 8; ++l) { s += ls[l]; c += lc[l]; }
#endif
        for (; i < i1; ++i) {
          s += d[i] > 0.f ? d[i] : 0.f;
          c += d[i] > 0.f ? 1.f : 0.f;
        }
        total += s;
        count += c;
      }
      sums[k] = total;
      counts[k] = count;
    }
  });
  double total = 0.0, count = 0.0;
  for (int64_t k = 0; k < chunks; ++k) { total += sums[k]; count += counts[k]; }
  return count > 0 ? total / count : 1.0;
}

// Element-wise kernels exposed for tests against torch.log1p / torch.expm1.
torch::Tensor log1p_pos_tensor(torch::Tensor x) {
  auto y = x.contiguous().clone();
  float* p = y.data_ptr<float>();
  const int64_t n = y.numel();
  for (int64_t i = 0; i < n; ++i) p[i] = log1p_pos(vmax(p[i], 0.f));
  return y;
}

torch::Tensor expm1_tensor(torch::Tensor x) {
  auto y = x.contiguous().clone();
  float* p = y.data_ptr<float>();
  const int64_t n = y.numel();
  for (int64_t i = 0; i < n; ++i) p[i] = expm1_(p[i]);
  return y;
}

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.doc() = "fovden fused CPU kernels (see fused.cpp)";
  m.def("prepare", &prepare, "warp + validity + features + pyramid + log compression, one pass");
  m.def("composite_finish", &composite_finish, "coarse-to-fine composite, expm1, re-modulation, history packing");
  m.def("depth_scale", &depth_scale, "mean depth of the pixels that hit (features.frame_depth_scale)");
  m.def("log1p_pos", &log1p_pos_tensor, "log1p(max(x, 0)) as the kernels compute it");
  m.def("expm1", &expm1_tensor, "expm1(x) as the kernels compute it");
}
