// Fused CPU kernels of fovden's per-frame fixed work (issue #6: "fused or compiled graphs where
// they help"). Each replaces a chain of full-resolution PyTorch ops that read and write the whole
// frame several times with one pass over it, threaded with at::parallel_for (PyTorch's own
// thread pool: no second OpenMP runtime competing for the cores).
//
// They compute what the PyTorch reference path computes (fovden.warp.reproject,
// fovden.model.features.linear_features, fovden.pyramid.build_pyramid, the log compression,
// FoveatedDenoiser._composite and _finish, MultiScaleDenoiser._combine_kernel), with the same
// taps, weights and decisions (grid_sample's unnormalisation and clipping, the validity tests,
// torch.lerp's two forms);
// where a different order of the same operations is cheaper (the bilinear blends as lerps with
// FMAs, separable upsampling) it says so, and results agree to float rounding;
// tests/test_fused.py checks every output against the reference path.
//
// Conventions: tensors are float32 (the history state float32 or float16), batch 1. Inputs are
// NCHW contiguous planes; layer results and kernel_combine's inputs may have any strides. Boxes
// are (x0, y0, x1, y1), half-open, in the pixels of their layer.
// Feature channel order is fovden.model.channels.FEATURE_CHANNELS:
//   illum.RGB (0-2), normal.XY (3-4), depth.Z (5), history.RGB (6-8), history.valid (9), and with
//   NetworkConfig.history_length history.length (10) = 1 / n, n the frames since disocclusion, and
//   with NetworkConfig.input_std accum.relstd (11), features.relative_std of the accumulated moments.

#include <torch/extension.h>
#include <ATen/Parallel.h>
#include <c10/util/Half.h>

#if defined(__AVX2__)
#include <immintrin.h>
#endif

#include <algorithm>
#include <climits>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <limits>
#include <type_traits>
#include <vector>

namespace {

constexpr int kFeat = 10;   // len(FEATURE_CHANNELS) without the history length
constexpr int kRow = 13;    // planar pyramid rows: the 10 features + the demodulation factor RGB,
constexpr int kLenRow = 13; // + the history length feature (1 / n) with it: 14 rows
constexpr int kStdRow = 14; // + accum.relstd with NetworkConfig.input_std: 15 rows
// features.relative_std's constants and features.LUMINANCE (Rec. 709), as fovden.model.features has them
constexpr float kRelStdEps = 1e-3f, kRelStdMax = 4.f;
constexpr float kLumR = 0.2126f, kLumG = 0.7152f, kLumB = 0.0722f;
constexpr int kState = 8;   // history state, pixel-interleaved: radiance RGB, depth, normal XYZ, n (0
                            // without the history length)

// ------------------------------------------------------------------------------------ prepare

// Everything one full-resolution feature row needs (pointers to NCHW planes).
struct FrameInputs {
  int W = 0, H = 0;
  const float* color[3];
  const float* albedo[3];
  const float* normal[3];
  const float* depth = nullptr;
  const float* motion[2];
  const void* prev = nullptr;    // (H, W, 8): radiance RGB, depth / prev_depth_scale, normal XYZ, n;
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
  float n_max = 0.f;             // history length clamp; 0 = no history length (10 features)
  int nrow = kRow;               // planar rows per level: kRow, kRow + 1 with the history length,
                                 // kRow + 2 with accum.relstd too; 2 more with the surface domain
  int nfeat = kFeat;             // features written per pixel: kFeat, kFeat + 1 or kFeat + 2
  float* length_out = nullptr;   // (H, W) this frame's n, with the history length
  // NetworkConfig.accumulate_input (features.accumulate_input; needs the history length):
  float alpha_min = 0.f;         // > 0: accumulate, blend weight max(alpha_min, 1 / n)
  const void* prev_acc = nullptr;  // (H, W, 4) the previous accumulated input [RGB, 0], the state's
                                   // dtype; null: none (the accumulation starts from this frame)
  void* acc_out = nullptr;       // (H, W, 4) this frame's, as kept (finite, float16 saturating)
  bool acc_half = false;         // acc_out (and prev_acc) float16
  bool moments = false;          // NetworkConfig.input_std: the acc's 4th channel is the luminance rms
                                 // (features.accumulate_input's moments), row kStdRow relative_std
  // The blank-albedo rule and the surface domain (features.unmodulated_albedo, surface_domain), both
  // read from the frame's own albedo: blank = a hit (depth > 0) whose albedo is below blank_thresh in
  // every channel (a NaN channel fails the comparison, as amax does in the reference).
  float blank_thresh = 0.f;      // BLANK_ALBEDO; 0: no pixel is blank (neither is wanted)
  bool blank_rule = false;       // NetworkConfig.unmodulated_blank_albedo: blank pixels get albedo 1
                                 // in d (blank_row writes the row's albedo to RowWork::alb)
  float color_scale = 1.f;       // the input exposure k (NetworkConfig.exposure_key): colour is read as k * color
  int dom_row = -1;              // >= 0 (NetworkConfig.domain_mask): the planar rows dom_row,
                                 // dom_row + 1 hold the domain [escaped, blank], averaged like the features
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

// One row of outputs: src[0..2] (planar radiance) times out_scale to the planes dst[0..2], and all
// 8 channel rows of src (null = zeros) interleaved into state[x * 8 + c], with stores that bypass
// the cache (the state keeps the radiance as it is: in the input exposure's units).
// A float16 state saturates at 65504 (radiance, and depth / scale, which src[3] already is).
template <typename T>
inline void write_outputs(const float* const src[8], float* const dst[3], int64_t n, T* state, float out_scale) {
  constexpr bool half = std::is_same<T, at::Half>::value;
  int64_t x = 0;
#if defined(__AVX2__)
  const __m256 os = _mm256_set1_ps(out_scale);
  const bool nt_state = half ? (reinterpret_cast<uintptr_t>(state) & 15) == 0 : aligned32(state);
  const bool nt_planes = aligned32(dst[0]) && aligned32(dst[1]) && aligned32(dst[2]);
  const __m256 cap = _mm256_set1_ps(kHalfMax);
  for (; x + 8 <= n; x += 8) {
    __m256 r[8];
    for (int c = 0; c < 8; ++c) r[c] = src[c] ? _mm256_loadu_ps(src[c] + x) : _mm256_setzero_ps();
    for (int c = 0; c < 3; ++c) store8(dst[c] + x, _mm256_mul_ps(r[c], os), nt_planes);
    if (half)
      for (int c = 0; c < 4; ++c) r[c] = _mm256_min_ps(r[c], cap);
    transpose8(r);
    for (int k = 0; k < 8; ++k) store_state8(state + (x + k) * 8, r[k], nt_state);
  }
#endif
  for (; x < n; ++x) {
    for (int c = 0; c < 3; ++c) dst[c][x] = src[c][x] * out_scale;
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

// A loop-invariant switch as a float (1 or 0) for the selects inside vectorised loops: GCC 12 leaves a
// loop scalar when a select's condition is a bool or int parameter ("no vectype for stmt"), not when
// it is a float comparison. Test it as on(f) (f != 0); the selected values are the bool's.
inline float flag(bool b) { return b ? 1.f : 0.f; }
inline bool on(float f) { return f != 0.f; }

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
  explicit RowWork(int W)
      : o00(W), dx(W), dy(W), on(W), wx(W), wy(W), inb(W), h(8 * static_cast<size_t>(W)), alb(3 * static_cast<size_t>(W)) {}
  std::vector<int32_t> o00, dx, dy;       // top-left tap (float offset in the state), +1 column / +1 row (0 off-frame)
  std::vector<int32_t> on;                // the nearest tap (history length only)
  std::vector<float> wx, wy;              // bilinear fractions (east, south)
  std::vector<float> inb;                 // 1 where the previous position is on screen
  std::vector<float> h;                   // (8, W) warped history planes: 7 bilinear, n nearest
  std::vector<float> alb;                 // (3, W) the row's albedo after the blank-albedo rule (blank_row)
};

// Row y's albedo, channel c, as d is made of it: the blank-albedo rule's (RowWork::alb, written by
// blank_row before the row's features) where it applies, else the input's.
inline const float* row_albedo(const FrameInputs& in, const RowWork& r, int y, int c) {
  return in.blank_rule ? r.alb.data() + static_cast<int64_t>(c) * in.W : in.albedo[c] + static_cast<int64_t>(y) * in.W;
}

// Bilinear taps of every pixel of row y at its previous position, border padding, as ATen's
// vectorised grid_sampler_2d (GridSamplerKernel.cpp, align_corners=false): unnormalise
// (g + 1) W/2 - 1/2, clip to [0, W-1], taps floor(i), floor(i) + 1 with fractions w, n. The
// blend is written as two lerps, top = a + w (b - a), bottom = c + w (d - c), top + n (bottom -
// top), with FMAs: the same weights as ATen's (1-w)(1-n) a + w(1-n) b + (1-w)n c + wn d, rounded
// differently (tests/test_fused.py), in 6 instead of 7 operations and 2 instead of 4 broadcasts.
// A tap beyond the last row / column points at the clipped one (there w or n is exactly 0).
// With Length, the history length n (state channel 7) is read at the nearest tap instead, as
// grid_sample's nearest mode picks it from the same clipped position: ix, iy rounded half to even
// (nearbyint, Vectorized::round), which the + 1.5 * 2^23 of the floor below already computes.
inline __m256 load8(const float* p) { return _mm256_loadu_ps(p); }
inline __m256 load8(const at::Half* p) { return _mm256_cvtph_ps(_mm_loadu_si128(reinterpret_cast<const __m128i*>(p))); }

template <typename T, bool Length>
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
    ix = vmin(max_x, vmax(0.f, ix));   // operand order: a NaN coordinate becomes 0, as in grid_sample
    iy = vmin(max_y, vmax(0.f, iy));
    // floor of ix, iy in [0, 2^22) without float -> int conversion (see expm1_): round to an
    // integer in the low mantissa bits, step back one where that rounded up
    const float rx = ix + 12582912.f, ry = iy + 12582912.f;
    const float fx = rx - 12582912.f, fy = ry - 12582912.f;
    const bool upx = fx > ix, upy = fy > iy;
    const int32_t xr = float_to_bits(rx) - 0x4B400000, yr = float_to_bits(ry) - 0x4B400000;   // nearbyint
    const int32_t x0 = xr - (upx ? 1 : 0);
    const int32_t y0 = yr - (upy ? 1 : 0);
    const float xw = upx ? fx - 1.f : fx, yn = upy ? fy - 1.f : fy;
    r.wx[x] = ix - xw;
    r.wy[x] = iy - yn;
    r.o00[x] = (y0 * W + x0) * kState;
    r.dx[x] = x0 + 1 < W ? kState : 0;
    r.dy[x] = y0 + 1 < H ? W * kState : 0;
    if (Length) r.on[x] = (yr * W + xr) * kState;   // the nearest tap: ix, iy rounded half to even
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
  if (Length) {
    float* hn = r.h.data() + static_cast<int64_t>(7) * W;
    for (int j = 0; j < W; ++j) hn[j] = static_cast<float>(prev[r.on[j] + 7]);
  }
}

// One row of linear full-resolution features: dst is (nrow, W), planar (channel c at dst + c W):
// the 10 features, illumination and history as radiance, then the demodulation factor d in
// 10-12 (per-scale demodulation: store_row divides by d averaged to its level); with
// in.per_scale false, illumination and history are divided here and d is 1 (x / 1 = x exactly).
// PerScale is a template parameter: with a run-time flag GCC no longer vectorises the pixel loop
// (measured: corner prepare 9.4 -> 17.0 ms). With the history length (in.n_max > 0) row 13 is the
// feature 1 / n, and n itself goes to in.length_out (a second, small loop).
inline const float* hs7(const RowWork& r, int W) { return r.h.data() + static_cast<int64_t>(7) * W; }

// features.accumulate_input on row y, after the history length loop: acc = lerp(warp(acc_prev),
// color, max(alpha_min, 1 / n)), the previous accumulated input read at the history's bilinear taps
// (history_taps' o00 / dx / dy / wx / wy, the same blend), torch.lerp's two forms; n = 1 where the
// history was rejected, so acc = color exactly there (weight 1). The illumination features f[0..2]
// become acc (divided by d here without per-scale demodulation), and acc_out keeps acc with the
// finite-history rule (non-finite -> 0; float16 saturating at 65504, as fovden.infer.keep_acc).
inline __m128 load4(const float* p) { return _mm_loadu_ps(p); }
inline __m128 load4(const at::Half* p) { return _mm_cvtph_ps(_mm_loadl_epi64(reinterpret_cast<const __m128i*>(p))); }
inline void store4(float* p, __m128 v) { _mm_storeu_ps(p, v); }
inline void store4(at::Half* p, __m128 v) {
  _mm_storel_epi64(reinterpret_cast<__m128i*>(p), _mm_cvtps_ph(v, _MM_FROUND_TO_NEAREST_INT));
}

// Bilinear blend of a pixel's 4-value accumulated input at its history taps (history_taps' blend).
template <typename T>
inline __m128 acc_taps(const T* prev, const RowWork& r, int x, int64_t down) {
  const T* p00 = prev + static_cast<int64_t>(r.o00[x] / kState) * 4;   // o00 = (y0 W + x0) kState
  const int64_t dx = r.dx[x] != 0 ? 4 : 0, dy = r.dy[x] != 0 ? down : 0;
  const __m128 a = load4(p00), b = load4(p00 + dx), c = load4(p00 + dy), d = load4(p00 + dy + dx);
  const __m128 w = _mm_set1_ps(r.wx[x]);
  const __m128 top = _mm_fmadd_ps(w, _mm_sub_ps(b, a), a);
  const __m128 bottom = _mm_fmadd_ps(w, _mm_sub_ps(d, c), c);
  return _mm_fmadd_ps(_mm_set1_ps(r.wy[x]), _mm_sub_ps(bottom, top), top);
}

// features.luminance and features.relative_std, in its order of operations (r*kR + g*kG) + b*kB,
// rms^2 recomputed from the rounded rms, max(L, 0) + eps, the bound last.
inline float luma(float r, float g, float b) { return (r * kLumR + g * kLumG) + b * kLumB; }
inline __m128 luma4(const __m128 c[3]) {
  return _mm_add_ps(_mm_add_ps(_mm_mul_ps(c[0], _mm_set1_ps(kLumR)), _mm_mul_ps(c[1], _mm_set1_ps(kLumG))),
                    _mm_mul_ps(c[2], _mm_set1_ps(kLumB)));
}
inline float relstd(float rms, float mean) {
  const float var = vmax(rms * rms - mean * mean, 0.f);
  return vmin(std::sqrt(var) / (vmax(mean, 0.f) + kRelStdEps), kRelStdMax);
}
inline __m128 relstd4(__m128 rms, __m128 mean) {
  const __m128 zero = _mm_setzero_ps();
  const __m128 var = _mm_max_ps(_mm_sub_ps(_mm_mul_ps(rms, rms), _mm_mul_ps(mean, mean)), zero);
  const __m128 q = _mm_div_ps(_mm_sqrt_ps(var), _mm_add_ps(_mm_max_ps(mean, zero), _mm_set1_ps(kRelStdEps)));
  return _mm_min_ps(q, _mm_set1_ps(kRelStdMax));
}

template <typename T>
void accumulate_row(const FrameInputs& in, int y, const RowWork& r, float* const f[]) {
  const int W = in.W;
  const int64_t row = static_cast<int64_t>(y) * W;
  const T* prev = in.prev != nullptr ? static_cast<const T*>(in.prev_acc) : nullptr;
  T* out = static_cast<T*>(in.acc_out) + row * 4;
  const float* nl = in.length_out + row;
  const float* col[3] = {in.color[0] + row, in.color[1] + row, in.color[2] + row};
  const float* alb[3] = {row_albedo(in, r, y, 0), row_albedo(in, r, y, 1), row_albedo(in, r, y, 2)};
  const float* dep = in.depth + row;
  constexpr bool half = std::is_same<T, at::Half>::value;
  const int64_t down = static_cast<int64_t>(W) * 4;
  const __m128 zero = _mm_setzero_ps(), one = _mm_set1_ps(1.f), halfv = _mm_set1_ps(0.5f);
  const __m128 amin = _mm_set1_ps(in.alpha_min), eps = _mm_set1_ps(in.eps), esc = _mm_set1_ps(in.escaped_factor);
  const __m128 sat = _mm_set1_ps(65504.f);
  const __m128 cs = _mm_set1_ps(in.color_scale);
  int x = 0;
  // 4 pixels at a time: their taps, a 4x4 transpose to R, G, B planes, the blend as ATen's
  // vectorised lerp (base + coeff (end - start), coeff = w or w - 1), the kept values transposed back
  for (; x + 4 <= W; x += 4) {
    __m128 h[4];
    for (int k = 0; k < 4; ++k) h[k] = prev != nullptr ? acc_taps(prev, r, x + k, down) : zero;
    _MM_TRANSPOSE4_PS(h[0], h[1], h[2], h[3]);
    const __m128 alpha = prev != nullptr ? _mm_max_ps(_mm_div_ps(one, _mm_loadu_ps(nl + x)), amin) : one;
    const __m128 low = _mm_cmplt_ps(alpha, halfv);
    const __m128 coeff = _mm_blendv_ps(_mm_sub_ps(alpha, one), alpha, low);
    const __m128 escaped = _mm_cmple_ps(_mm_loadu_ps(dep + x), zero);
    __m128 kept[4], v[3], e[3];
    for (int c = 0; c < 3; ++c) {
      e[c] = _mm_mul_ps(_mm_loadu_ps(col[c] + x), cs);
      v[c] = _mm_fmadd_ps(coeff, _mm_sub_ps(e[c], h[c]), _mm_blendv_ps(e[c], h[c], low));
      const __m128 d = _mm_blendv_ps(_mm_add_ps(_mm_loadu_ps(alb[c] + x), eps), esc, escaped);
      _mm_storeu_ps(f[c] + x, in.per_scale ? v[c] : _mm_div_ps(v[c], d));
      const __m128 finite = _mm_cmpeq_ps(_mm_sub_ps(v[c], v[c]), zero);   // false for inf and NaN
      const __m128 k = _mm_and_ps(finite, v[c]);
      kept[c] = half ? _mm_min_ps(k, sat) : k;
    }
    kept[3] = zero;
    if (in.moments) {   // rms = sqrt(lerp(h_rms^2, l^2, alpha)); relstd = sqrt(max(rms^2 - L^2, 0)) / (L + eps)
      const __m128 l = luma4(e), s0 = _mm_mul_ps(h[3], h[3]), s1 = _mm_mul_ps(l, l);
      const __m128 rms = _mm_sqrt_ps(_mm_fmadd_ps(coeff, _mm_sub_ps(s1, s0), _mm_blendv_ps(s1, s0, low)));
      _mm_storeu_ps(f[kStdRow] + x, relstd4(rms, luma4(v)));
      const __m128 k = _mm_and_ps(_mm_cmpeq_ps(_mm_sub_ps(rms, rms), zero), rms);
      kept[3] = half ? _mm_min_ps(k, sat) : k;
    }
    _MM_TRANSPOSE4_PS(kept[0], kept[1], kept[2], kept[3]);
    for (int k = 0; k < 4; ++k) store4(out + static_cast<int64_t>(x + k) * 4, kept[k]);
  }
  for (; x < W; ++x) {   // the same operations, one pixel at a time
    alignas(16) float h[4] = {0.f, 0.f, 0.f, 0.f};
    if (prev != nullptr) _mm_store_ps(h, acc_taps(prev, r, x, down));
    const float alpha = prev != nullptr ? vmax(1.f / nl[x], in.alpha_min) : 1.f;
    const bool low = alpha < 0.5f;
    const bool escaped = dep[x] <= 0.f;
    alignas(16) float kept[4] = {0.f, 0.f, 0.f, 0.f};
    float vs[3];
    for (int c = 0; c < 3; ++c) {
      const float s0 = h[c], e = col[c][x] * in.color_scale;
      const float v = std::fma(low ? alpha : alpha - 1.f, e - s0, low ? s0 : e);
      vs[c] = v;
      const float dc = escaped ? in.escaped_factor : alb[c][x] + in.eps;
      f[c][x] = in.per_scale ? v : v / dc;
      const float k = std::isfinite(v) ? v : 0.f;
      kept[c] = half ? vmin(k, 65504.f) : k;
    }
    if (in.moments) {   // the SIMD loop's moments, one pixel
      const float l = luma(col[0][x], col[1][x], col[2][x]), s0 = h[3] * h[3], s1 = l * l;
      const float rms = std::sqrt(std::fma(low ? alpha : alpha - 1.f, s1 - s0, low ? s0 : s1));
      f[kStdRow][x] = relstd(rms, luma(vs[0], vs[1], vs[2]));
      const float k = std::isfinite(rms) ? rms : 0.f;
      kept[3] = half ? vmin(k, 65504.f) : k;
    }
    store4(out + static_cast<int64_t>(x) * 4, _mm_load_ps(kept));
  }
}

// Row y's blank-albedo rule and surface domain, before the feature loop: with blank_rule the row's
// albedo in r.alb (1 in every channel of a blank pixel, the input elsewhere: features.unmodulated_albedo),
// with dom_row >= 0 the domain rows [escaped, blank] as 0 / 1 (features.surface_domain).
inline void blank_row(const FrameInputs& in, int y, RowWork& r, float* const f[]) {
  const int W = in.W;
  const int64_t row = static_cast<int64_t>(y) * W;
  const float *a0 = in.albedo[0] + row, *a1 = in.albedo[1] + row, *a2 = in.albedo[2] + row;
  const float* dep = in.depth + row;
  const float t = in.blank_thresh;
  if (in.blank_rule) {
    float *o0 = r.alb.data(), *o1 = o0 + W, *o2 = o1 + W;
    #pragma omp simd
    for (int x = 0; x < W; ++x) {
      const bool blank = (a0[x] < t) & (a1[x] < t) & (a2[x] < t) & (dep[x] > 0.f);
      o0[x] = blank ? 1.f : a0[x];
      o1[x] = blank ? 1.f : a1[x];
      o2[x] = blank ? 1.f : a2[x];
    }
  }
  if (in.dom_row >= 0) {
    float *esc = f[in.dom_row], *blk = f[in.dom_row + 1];
    #pragma omp simd
    for (int x = 0; x < W; ++x) {
      const bool escaped = dep[x] <= 0.f;
      esc[x] = escaped ? 1.f : 0.f;
      blk[x] = ((a0[x] < t) & (a1[x] < t) & (a2[x] < t) & !escaped) ? 1.f : 0.f;
    }
  }
}

template <bool PerScale>
void feature_row_impl(const FrameInputs& in, int y, RowWork& r, float* dst) {
  const int W = in.W;
  const int64_t row = static_cast<int64_t>(y) * W;
  const bool length = in.n_max > 0.f;
  if (in.prev != nullptr) {
    if (in.prev_half) {
      if (length) history_taps<at::Half, true>(in, y, r);
      else history_taps<at::Half, false>(in, y, r);
    } else {
      if (length) history_taps<float, true>(in, y, r);
      else history_taps<float, false>(in, y, r);
    }
  } else {   // first frame: zero history, nothing valid (what the reference path feeds), n = 1
    std::fill(r.h.begin(), r.h.end(), 0.f);
    std::fill(r.inb.begin(), r.inb.end(), 0.f);
  }
  const float* hs[7];
  for (int c = 0; c < 7; ++c) hs[c] = r.h.data() + static_cast<int64_t>(c) * W;
  const float *col0 = in.color[0] + row, *col1 = in.color[1] + row, *col2 = in.color[2] + row;
  const float *alb0 = row_albedo(in, r, y, 0), *alb1 = row_albedo(in, r, y, 1), *alb2 = row_albedo(in, r, y, 2);
  const float *n0 = in.normal[0] + row, *n1 = in.normal[1] + row, *n2 = in.normal[2] + row;
  const float* dep = in.depth + row;
  float* f[kRow + 4];
  for (int c = 0; c < in.nrow; ++c) f[c] = dst + static_cast<int64_t>(c) * W;
  constexpr bool per_scale = PerScale;
  if (in.blank_thresh > 0.f) blank_row(in, y, r, f);
  #pragma omp simd
  for (int x = 0; x < W; ++x) {
    const float depth = dep[x];
    const bool escaped = depth <= 0.f;
    // features.demodulation_factor: albedo + eps, 1 + eps where the ray escaped
    const float d0 = escaped ? in.escaped_factor : alb0[x] + in.eps;
    const float d1 = escaped ? in.escaped_factor : alb1[x] + in.eps;
    const float d2 = escaped ? in.escaped_factor : alb2[x] + in.eps;
    const float cs = in.color_scale;   // 1: exactly the colour
    f[0][x] = per_scale ? col0[x] * cs : col0[x] * cs / d0;
    f[1][x] = per_scale ? col1[x] * cs : col1[x] * cs / d1;
    f[2][x] = per_scale ? col2[x] * cs : col2[x] * cs / d2;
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
  if (length) {   // warp.reproject_history_length: n = valid ? min(n_prev + 1, n_max) : 1; feature 1 / n
    const float* np = hs7(r, W);
    float* nl = in.length_out + row;
    float* fl = f[kLenRow];
    const float* v = f[9];
    const float n_max = in.n_max;
    #pragma omp simd
    for (int x = 0; x < W; ++x) {
      const float n = v[x] != 0.f ? vmin(np[x] + 1.f, n_max) : 1.f;
      nl[x] = n;
      fl[x] = 1.f / n;
    }
  }
  if (in.alpha_min > 0.f) {
    if (in.acc_half) accumulate_row<at::Half>(in, y, r, f);
    else accumulate_row<float>(in, y, r, f);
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
  float* data = nullptr;                // (y1 - y0, x1 - x0, nfeat), contiguous
  bool compress = true;
  int nfeat = kFeat;                    // 10, 11 with the history length (row kLenRow), 12 with
                                        // accum.relstd (row kStdRow)
  int dom_row = -1;                     // >= 0: the domain rows (FrameInputs::dom_row), written to
  float* dom = nullptr;                 // (2, y1 - y0, x1 - x0), planar (NCHW)
  float* guide = nullptr;               // (5, H, W) planar, the whole level: infer.composite_guides'
                                        // [normal.X, normal.Y, depth / scale, escaped, blank] (needs dom_row)
};

// Per-thread row buffers: two child rows per level above 1, planar.
struct Scratch {
  explicit Scratch(int W) : work(W), tmp(static_cast<size_t>(W) * kFeat) {}
  RowWork work;
  std::vector<std::vector<float>> rows[2];   // (nrow, W_k) planar rows of every level below the top
  std::vector<float> tmp;                    // store_row's demodulated (and compressed) channels
};

// Row y of level L from a planar row src (nrow, L.W) into its output box, pixel-major (x, nfeat)
// as the UNets read it (channels-last): illumination and history divided by the level's d
// (features.demodulate), then log1p(max(x, 0)) on them (features.compress); the history length
// feature (row kLenRow) as it is, after history.valid.
// tmp: scratch of at least 10 (x1 - x0) floats.
inline void store_row(const LevelOut& L, int y, const float* src, float* tmp) {
  if (y < L.y0 || y >= L.y1 || L.x1 <= L.x0) return;
  const int64_t npx = L.x1 - L.x0;
  const int nf = L.nfeat;
  float* dst = L.data + static_cast<int64_t>(y - L.y0) * npx * nf;
  const float* ch[kFeat + 2];
  if (nf > kFeat) ch[kFeat] = src + static_cast<int64_t>(kLenRow) * L.W + L.x0;
  if (nf > kFeat + 1) ch[kFeat + 1] = src + static_cast<int64_t>(kStdRow) * L.W + L.x0;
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
  if (L.dom != nullptr) {   // the domain's two planes, as they are (means of 0 / 1)
    const int64_t plane = static_cast<int64_t>(L.y1 - L.y0) * npx;
    for (int c = 0; c < 2; ++c)
      std::memcpy(L.dom + c * plane + static_cast<int64_t>(y - L.y0) * npx,
                  src + static_cast<int64_t>(L.dom_row + c) * L.W + L.x0, sizeof(float) * npx);
  }
  int64_t p = 0;
#if defined(__AVX2__)
  for (; p + 8 <= npx; p += 8) {   // channels 0-7 of 8 pixels by a transpose, 8 and up one by one
    __m256 r[8];
    for (int c = 0; c < 8; ++c) r[c] = _mm256_loadu_ps(ch[c] + p);
    transpose8(r);
    for (int k = 0; k < 8; ++k) {
      float* o = dst + (p + k) * nf;
      _mm256_storeu_ps(o, r[k]);
      o[8] = ch[8][p + k];
      o[9] = ch[9][p + k];
      if (nf > kFeat) o[10] = ch[10][p + k];
      if (nf > kFeat + 1) o[11] = ch[11][p + k];
    }
  }
#endif
  for (; p < npx; ++p)
    for (int c = 0; c < nf; ++c) dst[p * nf + c] = ch[c][p];
}

// Row y of level k (0-based) into dst (nrow, W_k), planar, computing the rows below it recursively.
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
    for (int c = 0; c < in.nrow; ++c) {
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
  if (store) {
    store_row(levels[k], y, dst, scratch.tmp.data());
    const LevelOut& L = levels[k];
    if (L.guide != nullptr) {   // the composite's guide of this level: whole rows, 2x2 means as the features
      const int rows5[5] = {3, 4, 5, in.dom_row, in.dom_row + 1};   // in.dom_row: L.dom_row is set with a box only
      const int64_t gp = static_cast<int64_t>(L.H) * L.W;
      for (int c = 0; c < 5; ++c)
        std::memcpy(L.guide + c * gp + static_cast<int64_t>(y) * L.W, dst + static_cast<int64_t>(rows5[c]) * L.W,
                    sizeof(float) * L.W);
    }
  }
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

// The accumulated input kept between frames: contiguous float32 or float16 (1, H, W, 4), [RGB, 0].
// Returns whether it is float16.
bool check_acc(const torch::Tensor& t, const char* name, int64_t h, int64_t w) {
  TORCH_CHECK((t.dtype() == torch::kFloat32 || t.dtype() == torch::kFloat16) && t.dim() == 4 && t.size(0) == 1
              && t.size(1) == h && t.size(2) == w && t.size(3) == 4 && t.is_contiguous(),
              name, " must be a contiguous float32 or float16 (1, ", h, ", ", w, ", 4) tensor, got ",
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
// n_max > 0: the history length (NetworkConfig.history_length, warp.reproject_history_length):
// n = min(n_prev + 1, n_max) where valid, else 1, n_prev the state's channel 7 at the nearest tap;
// every level gets an 11th feature, 1 / n averaged to the level. n_max = 0: the 10 features.
//
// boxes[k] = (x0, y0, x1, y1) of level k+1 in its pixels; an empty box (x1 <= x0) writes nothing
// (the result is then a (1, 0, 0, C) tensor). Returns one (1, h, w, C) tensor per level, C = 10
// or 11, then this frame's n as a (1, 1, H, W) float32 plane for composite_finish's state (with
// n_max = 0 an empty (1, 1, 0, 0) tensor).
//
// alpha_min > 0: the accumulated input (NetworkConfig.accumulate_input, features.accumulate_input;
// needs n_max > 0): the illumination features are made of acc = lerp(warp(prev_acc), color,
// max(alpha_min, 1 / n)) instead of color, prev_acc (1, H, W, 4) read at the history's taps (None,
// or no prev: acc = color), and acc is written to acc_out (1, H, W, 4), float32 or float16, kept as
// fovden.infer.keep_acc keeps it. moments (NetworkConfig.input_std): the acc's 4th channel is the
// rms of the samples' luminance (features.accumulate_input with moments), and every level gets a
// 12th feature, accum.relstd (features.relative_std at full resolution, averaged to the level).
//
// blank_thresh > 0 (features.BLANK_ALBEDO): `albedo` is the frame's own, and a hit whose albedo is
// below it in every channel is blank. With blank_rule (NetworkConfig.unmodulated_blank_albedo), d is
// made of features.unmodulated_albedo's values (albedo 1 where blank), row by row: no albedo is
// written (composite_finish applies the same rule; kernels v30-v39 wrote it in a pass of their
// own before). With domain (NetworkConfig.domain_mask), the surface domain
// [escaped, blank] (features.surface_domain) is averaged to every level like the features
// (features.domain_pyramid) and written over each level's box as a (1, 2, h, w) planar tensor,
// appended after this frame's n (an empty box: a (1, 2, 0, 0) tensor).
//
// color_scale k (NetworkConfig.exposure_key, fovden.infer's input exposure): the colour is read as
// k * color everywhere (features, accumulation, moments); the history state and the accumulated
// input are kept in those units already (1: the colour as it is, bit for bit).
//
// guide_levels (scales, 1-based; needs domain): for each, the whole level's (1, 5, h, w) planar
// [normal.X, normal.Y, depth / depth_scale, escaped, blank] (fovden.infer.composite_guides, the foveated
// composite's guide, NetworkConfig.composite_geometry), copied from the level's rows as the pyramid
// computes them, appended last: composite_guide's values without its own pass over the frame (the
// same 2x2 means, rounded as the features are).
std::vector<torch::Tensor> prepare(torch::Tensor color, torch::Tensor albedo, torch::Tensor normal,
                                   torch::Tensor depth, torch::Tensor motion, c10::optional<torch::Tensor> prev,
                                   double prev_depth_scale,
                                   double depth_scale, double eps, double depth_tol, double normal_cos,
                                   std::vector<std::vector<int64_t>> boxes, bool compress, int64_t n_max,
                                   bool per_scale, c10::optional<torch::Tensor> prev_acc,
                                   c10::optional<torch::Tensor> acc_out, double alpha_min, bool moments,
                                   double blank_thresh, bool blank_rule, bool domain, double color_scale,
                                   std::vector<int64_t> guide_levels) {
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
  TORCH_CHECK(n_max >= 0 && n_max <= 2048, "n_max must be 0 (no history length) .. 2048, got ", n_max);
  in.n_max = static_cast<float>(n_max);
  TORCH_CHECK(!moments || alpha_min > 0.0, "moments (accum.relstd) need the accumulated input (alpha_min > 0)");
  in.moments = moments;
  in.nrow = moments ? kRow + 2 : n_max > 0 ? kRow + 1 : kRow;
  in.nfeat = moments ? kFeat + 2 : n_max > 0 ? kFeat + 1 : kFeat;
  in.blank_thresh = static_cast<float>(blank_thresh);
  TORCH_CHECK(blank_thresh > 0.0 || (!domain && !blank_rule),
              "the blank-albedo rule and the surface domain need blank_thresh > 0");
  in.blank_rule = blank_rule;
  TORCH_CHECK(color_scale > 0.0 && std::isfinite(color_scale), "color_scale must be finite and > 0, got ", color_scale);
  in.color_scale = static_cast<float>(color_scale);
  if (domain) {   // two more planar rows, after the features' (and d's)
    in.dom_row = in.nrow;
    in.nrow += 2;
  }
  torch::Tensor length_plane = n_max > 0 ? torch::empty({1, 1, H, W}, color.options())
                                         : torch::empty({1, 1, 0, 0}, color.options());
  if (n_max > 0) in.length_out = length_plane.data_ptr<float>();
  if (alpha_min > 0.0) {   // NetworkConfig.accumulate_input
    TORCH_CHECK(n_max > 0, "the accumulated input (alpha_min > 0) needs the history length (n_max > 0)");
    TORCH_CHECK(alpha_min <= 1.0, "alpha_min must be in (0, 1], got ", alpha_min);
    TORCH_CHECK(acc_out.has_value() && acc_out->defined(), "alpha_min > 0 needs acc_out");
    const bool out_half = check_acc(*acc_out, "acc_out", H, W);
    in.acc_half = out_half;
    in.acc_out = acc_out->data_ptr();
    in.alpha_min = static_cast<float>(alpha_min);
    if (prev_acc.has_value() && prev_acc->defined() && in.prev != nullptr) {
      TORCH_CHECK(check_acc(*prev_acc, "prev_acc", H, W) == out_half, "prev_acc and acc_out must have one dtype");
      in.prev_acc = prev_acc->data_ptr();
    }
  }
  // warp._base_grid: (arange + 0.5) * (2 / size) - 1, in float32
  in.step_x = static_cast<float>(2.0 / W);
  in.step_y = static_cast<float>(2.0 / H);
  in.base_x.resize(W);
  in.base_y.resize(H);
  for (int64_t x = 0; x < W; ++x) in.base_x[x] = (static_cast<float>(x) + 0.5f) * in.step_x - 1.f;
  for (int64_t y = 0; y < H; ++y) in.base_y[y] = (static_cast<float>(y) + 0.5f) * in.step_y - 1.f;

  const int n = static_cast<int>(boxes.size());
  std::vector<LevelOut> levels(n);
  std::vector<torch::Tensor> outputs, domains;
  int64_t h = H, w = W;
  for (int k = 0; k < n; ++k) {
    LevelOut& L = levels[k];
    L.W = static_cast<int>(w);
    L.H = static_cast<int>(h);
    L.compress = compress;
    L.nfeat = in.nfeat;
    const auto& b = boxes[k];
    TORCH_CHECK(b.size() == 4, "box of level ", k + 1, " must be (x0, y0, x1, y1)");
    if (b[2] > b[0] && b[3] > b[1]) {
      TORCH_CHECK(b[0] >= 0 && b[1] >= 0 && b[2] <= w && b[3] <= h,
                  "box of level ", k + 1, " lies outside the ", w, "x", h, " level");
      L.x0 = static_cast<int>(b[0]); L.y0 = static_cast<int>(b[1]);
      L.x1 = static_cast<int>(b[2]); L.y1 = static_cast<int>(b[3]);
      outputs.push_back(torch::empty({1, b[3] - b[1], b[2] - b[0], in.nfeat}, color.options()));
      L.data = outputs.back().data_ptr<float>();
      if (domain) {
        domains.push_back(torch::empty({1, 2, b[3] - b[1], b[2] - b[0]}, color.options()));
        L.dom = domains.back().data_ptr<float>();
        L.dom_row = in.dom_row;
      }
    } else {
      outputs.push_back(torch::empty({1, 0, 0, in.nfeat}, color.options()));
      if (domain) domains.push_back(torch::empty({1, 2, 0, 0}, color.options()));
    }
    h = (h + 1) / 2;
    w = (w + 1) / 2;
  }

  std::vector<torch::Tensor> guides;   // infer.composite_guides at the levels asked for (scales, 1-based)
  for (int64_t g : guide_levels) {
    TORCH_CHECK(g >= 1 && g <= n, "guide level ", g, " outside 1..", n);
    TORCH_CHECK(domain, "the composite's guides need the surface domain (domain=True)");
    LevelOut& L = levels[g - 1];
    TORCH_CHECK(L.guide == nullptr, "guide level ", g, " given twice");
    guides.push_back(torch::empty({1, 5, L.H, L.W}, color.options()));
    L.guide = guides.back().data_ptr<float>();
  }
  const int top = n - 1;
  at::parallel_for(0, levels[top].H, 1, [&](int64_t begin, int64_t end) {
    Scratch scratch(in.W);
    for (int s = 0; s < 2; ++s) {
      scratch.rows[s].resize(n);
      for (int k = 0; k < n; ++k) scratch.rows[s][k].resize(static_cast<size_t>(levels[k].W) * in.nrow);
    }
    std::vector<float> row(static_cast<size_t>(levels[top].W) * in.nrow);
    for (int64_t y = begin; y < end; ++y) level_row(in, levels, scratch, top, static_cast<int>(y), row.data(), true);
  });
  outputs.push_back(length_plane);
  outputs.insert(outputs.end(), domains.begin(), domains.end());
  outputs.insert(outputs.end(), guides.begin(), guides.end());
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

// The finite-history rule (fovden.infer.drop_non_finite): true when one row's radiance planes
// v (3, W), depth / scale dq (W) and normal planes nr[0..2] are all finite (NaN compares false).
inline bool row_finite(const float* v, const float* dq, const float* const nr[4], int64_t W) {
  int bad = 0;
  constexpr float big = std::numeric_limits<float>::max();
  #pragma omp simd reduction(+:bad)
  for (int64_t x = 0; x < W; ++x) {
    const bool ok = (std::fabs(v[x]) <= big) & (std::fabs(v[W + x]) <= big) & (std::fabs(v[2 * W + x]) <= big)
                    & (std::fabs(dq[x]) <= big) & (std::fabs(nr[0][x]) <= big) & (std::fabs(nr[1][x]) <= big)
                    & (std::fabs(nr[2][x]) <= big);
    bad += ok ? 0 : 1;
  }
  return bad == 0;
}

// ... and where a row is not: every value of a non-finite pixel is selected to 0 (not multiplied:
// 0 * NaN is NaN), radiance and depth in place, normal and length in copies (the inputs are never
// written; nr then points into fix). An escaped, normal-less pixel of length 0: the next frame
// rejects its history. Rare (sanitised inputs never get here), so scalar code.
inline void drop_non_finite(float* v, float* dq, const float* nr[4], int64_t W, std::vector<float>& fix) {
  fix.resize(4 * static_cast<size_t>(W));
  for (int c = 0; c < 4; ++c) {
    float* f = fix.data() + c * W;
    if (nr[c]) std::copy(nr[c], nr[c] + W, f);
    else std::fill(f, f + W, 0.f);
    nr[c] = f;
  }
  for (int64_t x = 0; x < W; ++x) {
    bool ok = std::isfinite(dq[x]);
    for (int c = 0; c < 3; ++c) ok = ok && std::isfinite(v[c * W + x]) && std::isfinite(nr[c][x]);
    if (ok) continue;
    for (int c = 0; c < 3; ++c) v[c * W + x] = 0.f;
    dq[x] = 0.f;
    for (int c = 0; c < 4; ++c) fix[c * W + x] = 0.f;
  }
}

// Whether a row of depth holds an escaped pixel (depth <= 0): a reduction, so it vectorises.
inline bool row_has_escaped(const float* depth_row, int64_t W) {
  int any = 0;
  #pragma omp simd reduction(+:any)
  for (int64_t x = 0; x < W; ++x) any += depth_row[x] <= 0.f ? 1 : 0;
  return any > 0;
}

}  // namespace

// Composite the layers coarse to fine in log-illumination, invert the compression, re-modulate,
// and write the packed history state, in one pass (FoveatedDenoiser._composite + _finish).
//
// base: the coarsest layer (whole, scale base_scale); finer[j] = (result, box, scale, region, r,
// b) from coarse to fine. radiance (1, 3, H, W) receives max(expm1(composite), 0) * d (d =
// albedo + eps, 1 + eps where the ray escaped); state (1, H, W, 8), float32 or float16, the next
// frame's history: that radiance, depth * (1 / depth_scale), normal, and the history length n
// from prepare's last output (length, (1, 1, H, W); None / empty: 0) per pixel (float16
// saturating at 65504; n is a small integer, exact). blank_thresh > 0: the blank-albedo rule
// (features.unmodulated_albedo, NetworkConfig.unmodulated_blank_albedo) on the frame's own albedo:
// d = 1 + eps where a hit's albedo is below it in every channel. out_scale: the radiance planes are
// multiplied by it (1 / the input exposure k), the state keeps the radiance in k's units.
// escaped_color (1, 3, H, W) or None: where the ray escaped (depth <= 0) the base composite is
// replaced by log1p(escaped_color * color_scale) before the finer layers blend in
// (NetworkConfig.composite_escaped_input; color_scale = k / (1 + eps)), or with escaped_last after
// them, so that the output there is the input (NetworkConfig.escaped_input): then its radiance is
// max(escaped_color * color_scale, 0) * (1 + eps) directly, what that log1p's expm1 gives to float
// rounding (infer.TorchBackend.finish computes the same). blank_acc (1, H, W, 4), the
// accumulated input as prepare kept it (float32 or float16, [RGB, rms]), or None: with the blank-albedo rule
// (blank_thresh > 0) a blank pixel's radiance is its RGB (NetworkConfig.blank_input; infer.blank_radiance).
void composite_finish(torch::Tensor radiance, torch::Tensor state, torch::Tensor base, int64_t base_scale,
                      std::vector<torch::Tensor> finer, std::vector<std::vector<int64_t>> boxes,
                      std::vector<int64_t> scales, std::vector<std::vector<int64_t>> regions,
                      std::vector<double> radii, std::vector<double> bands, double gaze_x, double gaze_y,
                      torch::Tensor albedo, torch::Tensor normal, torch::Tensor depth, double eps,
                      double depth_scale, c10::optional<torch::Tensor> length, double blank_thresh,
                      double out_scale, c10::optional<torch::Tensor> escaped_color, double color_scale,
                      bool escaped_last, c10::optional<torch::Tensor> blank_acc) {
  const int64_t H = radiance.size(2), W = radiance.size(3);
  check_plane(radiance, "radiance", 3, H, W);
  const float* len = nullptr;
  if (length.has_value() && length->defined() && length->numel() > 0) {
    check_plane(*length, "length", 1, H, W);
    len = length->data_ptr<float>();
  }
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
  const float bt = static_cast<float>(blank_thresh);
  TORCH_CHECK(out_scale > 0.0 && std::isfinite(out_scale), "out_scale must be finite and > 0, got ", out_scale);
  const float os = static_cast<float>(out_scale);
  const float* ecol = nullptr;   // NetworkConfig.composite_escaped_input: the noisy colour, (1, 3, H, W)
  if (escaped_color.has_value() && escaped_color->defined() && escaped_color->numel() > 0) {
    check_plane(*escaped_color, "escaped_color", 3, H, W);
    ecol = escaped_color->data_ptr<float>();
  }
  const float ecs = static_cast<float>(color_scale);
  const void* bacc = nullptr;   // NetworkConfig.blank_input: the accumulated input, interleaved [RGB, rms]
  bool bacc_half = false;
  if (blank_acc.has_value() && blank_acc->defined() && blank_acc->numel() > 0) {
    TORCH_CHECK(blank_thresh > 0.0, "composite_finish: blank_acc needs the blank-albedo rule (blank_thresh > 0)");
    TORCH_CHECK(blank_acc->dim() == 4 && blank_acc->size(0) == 1 && blank_acc->size(1) == H && blank_acc->size(2) == W
                && blank_acc->size(3) == 4 && blank_acc->is_contiguous(),
                "blank_acc must be a contiguous (1, ", H, ", ", W, ", 4) accumulated input, got ", blank_acc->sizes());
    bacc_half = blank_acc->scalar_type() == torch::kHalf;
    TORCH_CHECK(bacc_half || blank_acc->scalar_type() == torch::kFloat32, "blank_acc must be float32 or float16");
    bacc = blank_acc->data_ptr();
  }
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
    std::vector<float> dmod(static_cast<size_t>(W));   // d of one channel's row
    std::vector<float> one(static_cast<size_t>(W), 0.f);   // 1 where the albedo is blank (all 0 without the rule)
    std::vector<float> fix;   // drop_non_finite's normal / length rows, sized on first use
    for (int64_t y = begin; y < end; ++y) {
      blend_rows(B, brows, static_cast<int>(y), tmp.data());
      for (int c = 0; c < 3; ++c) upsample_cols(bcols, tmp.data() + c * B.w, v.data() + c * W);
      // an escaped pixel is its own input, log1p(k color / (1 + eps)): under the finer layers, or last
      if (ecol && !escaped_last) {   // composite_escaped_input: under the finer layers, log1p(k color / (1 + eps))
        const float* dr0 = dep + y * W;
        const bool any = row_has_escaped(dr0, W);
        for (int c = 0; any && c < 3; ++c) {
          const float* cc = ecol + c * plane + y * W;
          float* vc = v.data() + c * W;
          #pragma omp simd
          for (int64_t x = 0; x < W; ++x) {
            const float in = log1p_pos(cc[x] * ecs);   // computed for every pixel of the row: if-convertible
            vc[x] = dr0[x] <= 0.f ? in : vc[x];
          }
        }
      }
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
      // locals rather than the closure's references, and d in a loop of its own: so GCC 12 vectorises the
      // loops below (one loop over the references, selects and expm1_ together ran scalar, "no vectype")
      const float bt_ = bt, e_ = e, esc_ = esc;
      float blanks = 0.f;   // the row's blank pixels (exact: at most W, an integer below 2^24)
      if (bt_ > 0.f) {   // the rule's mask: a hit below bt in every channel (selects, so it vectorises)
        const float *a0 = alb + row, *a1 = alb + plane + row, *a2 = alb + 2 * plane + row;
        #pragma omp simd reduction(+:blanks)
        for (int64_t x = 0; x < W; ++x) {
          one[x] = (a0[x] < bt_ ? 1.f : 0.f) * (a1[x] < bt_ ? 1.f : 0.f) * (a2[x] < bt_ ? 1.f : 0.f)
                   * (dr[x] > 0.f ? 1.f : 0.f);
          blanks += one[x];
        }
      }
      for (int c = 0; c < 3; ++c) {   // max(expm1(.), 0) * d, in place: d first, then one loop of expm1_
        const float* a = alb + c * plane + row;
        float* vc = v.data() + c * W;
        float* dc = dmod.data();
        const float* o = one.data();
        #pragma omp simd
        for (int64_t x = 0; x < W; ++x) {
          const float ax = a[x];   // loaded unconditionally so the selects are if-convertible
          const float ar = o[x] != 0.f ? 1.f : ax;   // features.unmodulated_albedo (o is 0 without the rule)
          dc[x] = dr[x] <= 0.f ? esc_ : ar + e_;
        }
        #pragma omp simd
        for (int64_t x = 0; x < W; ++x) vc[x] = vmax(expm1_(vc[x]), 0.f) * dc[x];
      }
      if (ecol && escaped_last) {   // escaped_input: an escaped pixel's radiance, set last, is its input
        // max(k color / (1 + eps), 0) (1 + eps), what the log-domain round trip max(expm1(log1p(.)), 0) (1 + eps)
        // gives to float rounding, without a log1p for every pixel of a row with sky (kernels v71)
        const float ecs_ = ecs;
        const bool any = row_has_escaped(dr, W);
        for (int c = 0; any && c < 3; ++c) {
          const float* cc = ecol + c * plane + row;
          float* vc = v.data() + c * W;
          #pragma omp simd
          for (int64_t x = 0; x < W; ++x) {
            const float in = vmax(cc[x] * ecs_, 0.f) * esc_;   // computed for every pixel of the row: if-convertible
            vc[x] = dr[x] <= 0.f ? in : vc[x];
          }
        }
      }
      if (bacc && blanks > 0.f) {   // a blank pixel's radiance: its accumulated input (scalar: blank pixels are few)
        const float* o = one.data();
        for (int64_t x = 0; x < W; ++x) {
          if (o[x] == 0.f) continue;
          const int64_t q = (row + x) * 4;
          for (int c = 0; c < 3; ++c)
            v[c * W + x] = bacc_half ? static_cast<float>(static_cast<const at::Half*>(bacc)[q + c])
                                     : static_cast<const float*>(bacc)[q + c];
        }
      }
      // the radiance planes and the next frame's history, pixel-interleaved
      #pragma omp simd
      for (int64_t x = 0; x < W; ++x) dq[x] = dr[x] * inv_depth_scale;   // the state keeps depth / scale
      const float* nr[4] = {nrm + row, nrm + plane + row, nrm + 2 * plane + row, len ? len + row : nullptr};
      if (!row_finite(v.data(), dq.data(), nr, W)) drop_non_finite(v.data(), dq.data(), nr, W, fix);
      const float* const planes[kState] = {v.data(), v.data() + W, v.data() + 2 * W, dq.data(),
                                           nr[0], nr[1], nr[2], nr[3]};
      float* const outs[3] = {out + row, out + plane + row, out + 2 * plane + row};
      if (half_state) write_outputs(planes, outs, W, static_cast<at::Half*>(st) + row * kState, os);
      else write_outputs(planes, outs, W, static_cast<float*>(st) + row * kState, os);
    }
    stream_fence();
  });
}

// ------------------------------------------------------------------------ kernel combine

namespace {

// exp(x) by expm1_'s reduction (2^k (1 + expm1(r)) in one FMA): about 1-2 ulp, +inf from 88.72
// on like expf, 0 below -88 (where expf is denormal: a weight of at most 6e-39 next to one of 1).
inline float exp_(float x) {
  const float xc = vmin(89.f, vmax(x, -88.f));
  const float t = xc * 1.44269504088896341f;
  const float shifted = t + 12582912.f;
  const int32_t ki = float_to_bits(shifted) - 0x4B400000;
  const float k = shifted - 12582912.f;
  const float r = std::fma(k, 2.12194440e-4f, std::fma(k, -0.693359375f, xc));
  float q = 1.f / 40320.f;
  q = std::fma(q, r, 1.f / 5040.f);
  q = std::fma(q, r, 1.f / 720.f);
  q = std::fma(q, r, 1.f / 120.f);
  q = std::fma(q, r, 1.f / 24.f);
  q = std::fma(q, r, 1.f / 6.f);
  q = std::fma(q, r, 0.5f);
  const float p = std::fma(r * r, q, r);          // expm1(r)
  const int32_t k1 = ki >> 1, k2 = ki - k1;
  const float s1 = bits_to_float((k1 + 127) << 23), s2 = bits_to_float((k2 + 127) << 23);
  const float s = s1 * s2;
  const float y = ki < 128 ? std::fma(s, p, s) : (p + 1.f) * s1 * s2;
  return x > 89.f ? INFINITY : (x < -88.f ? 0.f : y);
}

// exp(x) for x <= 0 (a softmax's exp(l - max)): exp_ without the overflow branch, and 0 below
// -87.3 (2^k with k <= -127 is built as 0 instead of a denormal: a weight of at most 1e-38 next to
// the largest one, 1).
inline float exp_neg(float x) {
  const float xc = vmax(x, -88.f);
  const float t = xc * 1.44269504088896341f;
  const float shifted = t + 12582912.f;
  const int32_t ki = float_to_bits(shifted) - 0x4B400000;
  const float k = shifted - 12582912.f;
  const float r = std::fma(k, 2.12194440e-4f, std::fma(k, -0.693359375f, xc));
  float q = 1.f / 40320.f;
  q = std::fma(q, r, 1.f / 5040.f);
  q = std::fma(q, r, 1.f / 720.f);
  q = std::fma(q, r, 1.f / 120.f);
  q = std::fma(q, r, 1.f / 24.f);
  q = std::fma(q, r, 1.f / 6.f);
  q = std::fma(q, r, 0.5f);
  const float p = std::fma(r * r, q, r);
  const float s = bits_to_float(vmax(ki + 127, 0) << 23);
  return std::fma(s, p, s);
}

// A (1, C, h, w) float32 tensor of any strides.
struct View {
  const float* p = nullptr;
  int64_t sc = 0, sy = 0, sx = 0;
  int C = 0;
};

View make_view(const torch::Tensor& t, const char* name, int64_t c, int64_t h, int64_t w, bool at_least_c) {
  TORCH_CHECK(t.device().is_cpu() && t.dtype() == torch::kFloat32 && t.dim() == 4 && t.size(0) == 1,
              name, " must be a float32 CPU (1, C, h, w) tensor, got ", t.dtype(), " ", t.sizes());
  TORCH_CHECK((at_least_c ? t.size(1) >= c : t.size(1) == c) && t.size(2) == h && t.size(3) == w,
              name, " must be (1, ", c, ", ", h, ", ", w, "), got ", t.sizes());
  View v;
  v.p = t.data_ptr<float>();
  v.sc = t.stride(1); v.sy = t.stride(2); v.sx = t.stride(3);
  v.C = static_cast<int>(t.size(1));
  return v;
}

// Channels [c0, c0 + nc) of pixels [x0, x0 + n) of row y, planar: channel c0 + q of pixel x0 + i
// to dst[q * ds + i]. NCHW rows are copied; channels-last pixels (channel stride 1, e.g. the UNet's
// output at inference, where a pixel's 36 logits are contiguous) are read 8 channels x 8 pixels at
// a time and transposed in registers; other strides one value at a time.
void gather_row(const View& v, int y, int x0, int n, int c0, int nc, float* dst, int64_t ds) {
  const float* base = v.p + y * v.sy + x0 * v.sx;
  if (v.sx == 1) {
    for (int q = 0; q < nc; ++q) std::memcpy(dst + q * ds, base + (c0 + q) * v.sc, sizeof(float) * n);
    return;
  }
#if defined(__AVX2__)
  if (v.sc == 1 && v.C >= 8) {
    for (int cs = c0; cs < c0 + nc; cs += 8) {
      const int cb = vmin(cs, v.C - 8);       // the 8 channels read all belong to the pixel
      const int cnt = vmin(8, c0 + nc - cs);  // wanted: cs .. cs + cnt - 1, at r[cs - cb ..]
      float* d = dst + (cs - c0) * ds;
      int i = 0;
      for (; i + 8 <= n; i += 8) {
        __m256 r[8];
        for (int k = 0; k < 8; ++k) r[k] = _mm256_loadu_ps(base + (i + k) * v.sx + cb);
        transpose8(r);
        for (int q = 0; q < cnt; ++q) _mm256_storeu_ps(d + q * ds + i, r[cs - cb + q]);
      }
      for (; i < n; ++i)
        for (int q = 0; q < cnt; ++q) d[q * ds + i] = base[i * v.sx + cs + q];
    }
    return;
  }
#endif
  for (int q = 0; q < nc; ++q)
    for (int i = 0; i < n; ++i) dst[q * ds + i] = base[i * v.sx + (c0 + q) * v.sc];
}

// One code path for 16 pixels (AVX-512F), 8 (AVX2 + FMA) and 1 (a row's remainder, and builds
// without AVX2): the per-pixel combine (stage_pixels) is written once over these lane types.
// vmax keeps the scalar one's operand order (a < b ? b : a) and exp_v / exp_neg_v are exp_ /
// exp_neg operation for operation, so every lane type gives the same bits.
struct Lane1 {
  float v;
  static Lane1 load(const float* p) { return {*p}; }
  static Lane1 all(float x) { return {x}; }
  void store(float* p) const { *p = v; }
};
inline Lane1 operator+(Lane1 a, Lane1 b) { return {a.v + b.v}; }
inline Lane1 operator-(Lane1 a, Lane1 b) { return {a.v - b.v}; }
inline Lane1 operator*(Lane1 a, Lane1 b) { return {a.v * b.v}; }
inline Lane1 operator/(Lane1 a, Lane1 b) { return {a.v / b.v}; }
inline Lane1 vmax(Lane1 a, Lane1 b) { return {vmax(a.v, b.v)}; }
inline Lane1 fma_(Lane1 a, Lane1 b, Lane1 c) { return {std::fma(a.v, b.v, c.v)}; }
inline Lane1 exp_v(Lane1 x) { return {exp_(x.v)}; }
inline Lane1 exp_neg_v(Lane1 x) { return {exp_neg(x.v)}; }
inline Lane1 sqrt_v(Lane1 x) { return {std::sqrt(x.v)}; }
inline Lane1 vmin(Lane1 a, Lane1 b) { return {b.v < a.v ? b.v : a.v}; }
inline Lane1 select_ge(Lane1 x, Lane1 t, Lane1 a, Lane1 b) { return {x.v >= t.v ? a.v : b.v}; }   // x >= t ? a : b

#if defined(__AVX2__) && defined(__FMA__)
struct Lane8 {
  __m256 v;
  static Lane8 load(const float* p) { return {_mm256_loadu_ps(p)}; }
  static Lane8 all(float x) { return {_mm256_set1_ps(x)}; }
  void store(float* p) const { _mm256_storeu_ps(p, v); }
};
inline Lane8 operator+(Lane8 a, Lane8 b) { return {_mm256_add_ps(a.v, b.v)}; }
inline Lane8 operator-(Lane8 a, Lane8 b) { return {_mm256_sub_ps(a.v, b.v)}; }
inline Lane8 operator*(Lane8 a, Lane8 b) { return {_mm256_mul_ps(a.v, b.v)}; }
inline Lane8 operator/(Lane8 a, Lane8 b) { return {_mm256_div_ps(a.v, b.v)}; }
inline Lane8 vmax(Lane8 a, Lane8 b) { return {_mm256_max_ps(b.v, a.v)}; }   // b > a ? b : a
inline Lane8 fma_(Lane8 a, Lane8 b, Lane8 c) { return {_mm256_fmadd_ps(a.v, b.v, c.v)}; }
inline Lane8 sqrt_v(Lane8 x) { return {_mm256_sqrt_ps(x.v)}; }
inline Lane8 vmin(Lane8 a, Lane8 b) { return {_mm256_min_ps(b.v, a.v)}; }   // b < a ? b : a
inline Lane8 select_ge(Lane8 x, Lane8 t, Lane8 a, Lane8 b) {
  return {_mm256_blendv_ps(b.v, a.v, _mm256_cmp_ps(x.v, t.v, _CMP_GE_OQ))};
}
// exp_'s reduction of clamped x to 2^ki (1 + expm1(r)): returns expm1(r), ki in *ki_out.
inline __m256 exp_poly8(__m256 xc, __m256i* ki_out) {
  const __m256 t = _mm256_mul_ps(xc, _mm256_set1_ps(1.44269504088896341f));
  const __m256 shifted = _mm256_add_ps(t, _mm256_set1_ps(12582912.f));
  *ki_out = _mm256_sub_epi32(_mm256_castps_si256(shifted), _mm256_set1_epi32(0x4B400000));
  const __m256 k = _mm256_sub_ps(shifted, _mm256_set1_ps(12582912.f));
  const __m256 r = _mm256_fmadd_ps(k, _mm256_set1_ps(2.12194440e-4f),
                                   _mm256_fmadd_ps(k, _mm256_set1_ps(-0.693359375f), xc));
  __m256 q = _mm256_set1_ps(1.f / 40320.f);
  q = _mm256_fmadd_ps(q, r, _mm256_set1_ps(1.f / 5040.f));
  q = _mm256_fmadd_ps(q, r, _mm256_set1_ps(1.f / 720.f));
  q = _mm256_fmadd_ps(q, r, _mm256_set1_ps(1.f / 120.f));
  q = _mm256_fmadd_ps(q, r, _mm256_set1_ps(1.f / 24.f));
  q = _mm256_fmadd_ps(q, r, _mm256_set1_ps(1.f / 6.f));
  q = _mm256_fmadd_ps(q, r, _mm256_set1_ps(0.5f));
  return _mm256_fmadd_ps(_mm256_mul_ps(r, r), q, r);
}
inline Lane8 exp_v(Lane8 x) {
  const __m256 xc = _mm256_min_ps(_mm256_max_ps(_mm256_set1_ps(-88.f), x.v), _mm256_set1_ps(89.f));
  __m256i ki;
  const __m256 p = exp_poly8(xc, &ki);
  const __m256i k1 = _mm256_srai_epi32(ki, 1), k2 = _mm256_sub_epi32(ki, k1);
  const __m256i bias = _mm256_set1_epi32(127);
  const __m256 s1 = _mm256_castsi256_ps(_mm256_slli_epi32(_mm256_add_epi32(k1, bias), 23));
  const __m256 s2 = _mm256_castsi256_ps(_mm256_slli_epi32(_mm256_add_epi32(k2, bias), 23));
  const __m256 s = _mm256_mul_ps(s1, s2);
  const __m256 small = _mm256_fmadd_ps(s, p, s);
  const __m256 big = _mm256_mul_ps(_mm256_mul_ps(_mm256_add_ps(p, _mm256_set1_ps(1.f)), s1), s2);
  const __m256 is_small = _mm256_castsi256_ps(_mm256_cmpgt_epi32(_mm256_set1_epi32(128), ki));
  __m256 y = _mm256_blendv_ps(big, small, is_small);
  y = _mm256_blendv_ps(y, _mm256_set1_ps(INFINITY), _mm256_cmp_ps(x.v, _mm256_set1_ps(89.f), _CMP_GT_OQ));
  y = _mm256_blendv_ps(y, _mm256_setzero_ps(), _mm256_cmp_ps(x.v, _mm256_set1_ps(-88.f), _CMP_LT_OQ));
  return {y};
}
inline Lane8 exp_neg_v(Lane8 x) {
  const __m256 xc = _mm256_max_ps(_mm256_set1_ps(-88.f), x.v);
  __m256i ki;
  const __m256 p = exp_poly8(xc, &ki);
  const __m256i e = _mm256_max_epi32(_mm256_add_epi32(ki, _mm256_set1_epi32(127)), _mm256_setzero_si256());
  const __m256 s = _mm256_castsi256_ps(_mm256_slli_epi32(e, 23));
  return {_mm256_fmadd_ps(s, p, s)};
}
#endif

#if defined(__AVX512F__)
// The same operations on 16 pixels.
struct Lane16 {
  __m512 v;
  static Lane16 load(const float* p) { return {_mm512_loadu_ps(p)}; }
  static Lane16 all(float x) { return {_mm512_set1_ps(x)}; }
  void store(float* p) const { _mm512_storeu_ps(p, v); }
};
inline Lane16 operator+(Lane16 a, Lane16 b) { return {_mm512_add_ps(a.v, b.v)}; }
inline Lane16 operator-(Lane16 a, Lane16 b) { return {_mm512_sub_ps(a.v, b.v)}; }
inline Lane16 operator*(Lane16 a, Lane16 b) { return {_mm512_mul_ps(a.v, b.v)}; }
inline Lane16 operator/(Lane16 a, Lane16 b) { return {_mm512_div_ps(a.v, b.v)}; }
inline Lane16 vmax(Lane16 a, Lane16 b) { return {_mm512_max_ps(b.v, a.v)}; }
inline Lane16 fma_(Lane16 a, Lane16 b, Lane16 c) { return {_mm512_fmadd_ps(a.v, b.v, c.v)}; }
inline Lane16 sqrt_v(Lane16 x) { return {_mm512_sqrt_ps(x.v)}; }
inline Lane16 vmin(Lane16 a, Lane16 b) { return {_mm512_min_ps(b.v, a.v)}; }
inline Lane16 select_ge(Lane16 x, Lane16 t, Lane16 a, Lane16 b) {
  return {_mm512_mask_blend_ps(_mm512_cmp_ps_mask(x.v, t.v, _CMP_GE_OQ), b.v, a.v)};
}
// exp_poly8 on 16 lanes.
inline __m512 exp_poly16(__m512 xc, __m512i* ki_out) {
  const __m512 t = _mm512_mul_ps(xc, _mm512_set1_ps(1.44269504088896341f));
  const __m512 shifted = _mm512_add_ps(t, _mm512_set1_ps(12582912.f));
  *ki_out = _mm512_sub_epi32(_mm512_castps_si512(shifted), _mm512_set1_epi32(0x4B400000));
  const __m512 k = _mm512_sub_ps(shifted, _mm512_set1_ps(12582912.f));
  const __m512 r = _mm512_fmadd_ps(k, _mm512_set1_ps(2.12194440e-4f),
                                   _mm512_fmadd_ps(k, _mm512_set1_ps(-0.693359375f), xc));
  __m512 q = _mm512_set1_ps(1.f / 40320.f);
  q = _mm512_fmadd_ps(q, r, _mm512_set1_ps(1.f / 5040.f));
  q = _mm512_fmadd_ps(q, r, _mm512_set1_ps(1.f / 720.f));
  q = _mm512_fmadd_ps(q, r, _mm512_set1_ps(1.f / 120.f));
  q = _mm512_fmadd_ps(q, r, _mm512_set1_ps(1.f / 24.f));
  q = _mm512_fmadd_ps(q, r, _mm512_set1_ps(1.f / 6.f));
  q = _mm512_fmadd_ps(q, r, _mm512_set1_ps(0.5f));
  return _mm512_fmadd_ps(_mm512_mul_ps(r, r), q, r);   // expm1(r)
}
inline Lane16 exp_v(Lane16 x) {
  const __m512 xc = _mm512_min_ps(_mm512_max_ps(_mm512_set1_ps(-88.f), x.v), _mm512_set1_ps(89.f));
  __m512i ki;
  const __m512 p = exp_poly16(xc, &ki);
  const __m512i k1 = _mm512_srai_epi32(ki, 1), k2 = _mm512_sub_epi32(ki, k1);
  const __m512i bias = _mm512_set1_epi32(127);
  const __m512 s1 = _mm512_castsi512_ps(_mm512_slli_epi32(_mm512_add_epi32(k1, bias), 23));
  const __m512 s2 = _mm512_castsi512_ps(_mm512_slli_epi32(_mm512_add_epi32(k2, bias), 23));
  const __m512 s = _mm512_mul_ps(s1, s2);
  const __m512 small = _mm512_fmadd_ps(s, p, s);
  const __m512 big = _mm512_mul_ps(_mm512_mul_ps(_mm512_add_ps(p, _mm512_set1_ps(1.f)), s1), s2);
  __m512 y = _mm512_mask_blend_ps(_mm512_cmpgt_epi32_mask(_mm512_set1_epi32(128), ki), big, small);
  y = _mm512_mask_blend_ps(_mm512_cmp_ps_mask(x.v, _mm512_set1_ps(89.f), _CMP_GT_OQ), y, _mm512_set1_ps(INFINITY));
  y = _mm512_mask_blend_ps(_mm512_cmp_ps_mask(x.v, _mm512_set1_ps(-88.f), _CMP_LT_OQ), y, _mm512_setzero_ps());
  return {y};
}
inline Lane16 exp_neg_v(Lane16 x) {
  const __m512 xc = _mm512_max_ps(_mm512_set1_ps(-88.f), x.v);
  __m512i ki;
  const __m512 p = exp_poly16(xc, &ki);
  const __m512i e = _mm512_max_epi32(_mm512_add_epi32(ki, _mm512_set1_epi32(127)), _mm512_setzero_si512());
  const __m512 s = _mm512_castsi512_ps(_mm512_slli_epi32(e, 23));
  return {_mm512_fmadd_ps(s, p, s)};
}
#endif

// torch.sigmoid's CPU form, 1 / (1 + exp(-x)): exactly 0 and 1 at the extremes.
template <class V> inline V sigmoid_v(V x) { return V::all(1.f) / (V::all(1.f) + exp_v(V::all(0.f) - x)); }

constexpr int kTile = 64;   // pixels per logit tile: (36, 64) floats, 9 KB, stays in L1
constexpr int kBoxNormalSquarings = 6;   // filtering.BOX_NORMAL_SQUARINGS: the box's normal weight (n_j . n)^64

struct CombineSetup {
  View raw, feat, coarse, dom, again, cgeo;
  bool has_coarse = false;
  bool band = false;   // NetworkConfig.band_gain: logit C - 1 is compositor.b
  bool has_domain = false;   // NetworkConfig.domain_mask: taps weighted by filtering.domain_similarity
  bool has_again = false;    // the compositor weight a times a_gain (with the domain, at scales with a coarser one)
  bool has_geo = false;      // NetworkConfig.coarse_geometry: the compositor and the band shrinkage read
                             // min(J, max(coarse, box_cap * f_kernel)), J the joint bilateral upsampling of the
                             // coarser result (cgeo), f_kernel the kernel's result before the box step
  bool shrink = false;       // var_F is computed: NetworkConfig.shrink_detail / shrink_coarse at scales with a
                             // coarser one, shrink_box at every scale
  bool box = false;          // the shrinkage towards the input's edge-stopped box mean (shrink_box)
  float lam_b = 0.f, lam_a = 0.f, lam_t = 0.f;   // their lambdas (0: that gain is 1)
  float var_scale = 1.f;     // 4^-(scale - 1) (filtering.input_variance)
  float inv_nmax = 1.f;      // 1 / NetworkConfig.shrink_n_max
  int lum = -1;              // with shrink: the illumination ring's plane of the luminance
  int geo = -1;              // with box: the ring's planes of normal.X, normal.Y, depth.Z (3)
  float inv_sz = 1.f;        // with box: 1 / filtering.BOX_DEPTH_SIGMA
  float box_cap = 2.f;       // with box: filtering.BOX_CAP, T <= max(f, box_cap * max(expm1(coarse), 0)),
                             // at the coarsest scale max(f, box_cap * the input)
  int ip = 3, hp = 4;        // planes of the illumination / history rings: + the 2 domain planes with it
  int h = 0, w = 0, hc = 0, wc = 0;
  int k = 5, kh = 3, r = 2, rh = 1, K2 = 25, KH2 = 9, n2 = 34, C = 36;
  Taps rows, cols;   // low_pass's bilinear taps (scale 2) of every frame row / column
};

// Per-thread row buffers. Rings keyed by row index (tag = the row a slot holds): the linear
// illumination (3 planes, replicate-padded by r; then the domain's 2 with has_domain), the masked
// history (hist * valid RGB and valid, padded by rh; then the domain's 2 with has_domain), the per-row results of pass 1 (f RGB, h RGB, alpha, a, and sigmoid of
// compositor.b with the band gain; with shrink a is sigmoid alone, then var_F and a_gain; with the box
// and has_geo the kernel's f before the box step, RGB; kStagePlanes) and the column-upsampled rows of
// down(f) (3 planes).
constexpr int kStagePlanes = 14;

struct CombineWork {
  explicit CombineWork(const CombineSetup& S)
      : wp(S.w + 2 * S.r), wq(S.w + 2 * S.rh), ni(2 * S.r + 2), nh(2 * S.rh + 2),
        illum(static_cast<size_t>(ni) * S.ip * wp), hist(static_cast<size_t>(nh) * S.hp * wq),
        itag(ni, -1), htag(nh, -1), stage(4 * kStagePlanes * static_cast<size_t>(S.w)), up(2 * 3 * static_cast<size_t>(S.w)),
        down(3 * static_cast<size_t>(S.wc) + 8), coarse(3 * static_cast<size_t>(S.w)),
        L(static_cast<size_t>(S.C) * kTile), ag(S.has_again ? static_cast<size_t>(S.w) : 0),
        fx(S.shrink ? (S.box && S.has_coarse ? 5 : 2) * static_cast<size_t>(kTile) : 0), gb(S.shrink ? static_cast<size_t>(S.w) : 0),
        ga(S.shrink ? static_cast<size_t>(S.w) : 0), cg(S.has_geo ? 3 * static_cast<size_t>(S.w) : 0) {}
  int wp, wq, ni, nh;
  std::vector<float> illum, hist;
  std::vector<int> itag, htag;
  std::vector<float> stage, up, down, coarse, L, ag;
  std::vector<float> fx, gb, ga, cg;   // cg: a row's J (has_geo); with shrink: a tile's 1 / n and relstd (with box and a coarser scale then
                                  // the box's cap, box_cap * max(expm1(coarse), 0), RGB); a row's effective b and a
  float* stage_row(const CombineSetup& S, int y) {
    return stage.data() + static_cast<size_t>(y & 3) * kStagePlanes * S.w;
  }
  float* up_row(const CombineSetup& S, int ci) { return up.data() + static_cast<size_t>(ci & 1) * 3 * S.w; }
};

// Planes [c0, c0 + nc) of a ring row of width wpad, replicate-padded by r on both sides.
inline void pad_planes(float* d, int c0, int nc, int64_t wpad, int r, int w) {
  for (int c = c0; c < c0 + nc; ++c) {
    float* q = d + c * wpad;
    for (int x = 0; x < r; ++x) { q[x] = q[r]; q[r + w + x] = q[r + w - 1]; }
  }
}

// max(expm1(illum), 0) of row yy, replicate-padded: 3 planes of wp at the returned pointer (then
// the domain's 2 planes with has_domain).
const float* illum_row(const CombineSetup& S, CombineWork& W, int yy) {
  const int slot = yy % W.ni;
  float* d = W.illum.data() + static_cast<size_t>(slot) * S.ip * W.wp;
  if (W.itag[slot] == yy) return d;
  W.itag[slot] = yy;
  gather_row(S.feat, yy, 0, S.w, 0, 3, d + S.r, W.wp);
  for (int c = 0; c < 3; ++c) {
    float* q = d + c * W.wp;
    #pragma omp simd
    for (int x = S.r; x < S.r + S.w; ++x) q[x] = vmax(expm1_(q[x]), 0.f);
  }
  pad_planes(d, 0, 3, W.wp, S.r, S.w);
  if (S.has_domain) {
    gather_row(S.dom, yy, 0, S.w, 0, 2, d + 3 * W.wp + S.r, W.wp);
    pad_planes(d, 3, 2, W.wp, S.r, S.w);
  }
  if (S.shrink) {   // features.luminance of the linear illumination, as the reference's order
    const float *q0 = d, *q1 = d + W.wp, *q2 = d + 2 * W.wp;
    float* q = d + S.lum * W.wp;
    #pragma omp simd
    for (int x = 0; x < W.wp; ++x) q[x] = luma(q0[x], q1[x], q2[x]);
  }
  if (S.box) {   // the box mean's edge-stopping features: normal.X, normal.Y, depth.Z
    gather_row(S.feat, yy, 0, S.w, 3, 3, d + S.geo * W.wp + S.r, W.wp);
    pad_planes(d, S.geo, 3, W.wp, S.r, S.w);
  }
  return d;
}

// max(expm1(history), 0) * valid (RGB) and valid of row yy, replicate-padded: 4 planes of wq.
const float* hist_row(const CombineSetup& S, CombineWork& W, int yy) {
  const int slot = yy % W.nh;
  float* d = W.hist.data() + static_cast<size_t>(slot) * S.hp * W.wq;
  if (W.htag[slot] == yy) return d;
  W.htag[slot] = yy;
  gather_row(S.feat, yy, 0, S.w, 6, 4, d + S.rh, W.wq);
  const float* v = d + 3 * W.wq;
  for (int c = 0; c < 3; ++c) {
    float* q = d + c * W.wq;
    #pragma omp simd
    for (int x = S.rh; x < S.rh + S.w; ++x) q[x] = vmax(expm1_(q[x]), 0.f) * v[x];
  }
  pad_planes(d, 0, 4, W.wq, S.rh, S.w);
  if (S.has_domain) {
    gather_row(S.dom, yy, 0, S.w, 0, 2, d + 4 * W.wq + S.rh, W.wq);
    pad_planes(d, 4, 2, W.wq, S.rh, S.w);
  }
  return d;
}

// luma on vectors (features.luminance's order).
template <class V> inline V luma_v(V r, V g, V b) {
  return (r * V::all(kLumR) + g * V::all(kLumG)) + b * V::all(kLumB);
}

// filtering.domain_similarity of a tap's domain (e, b) to the centre's (ce, cb):
// 1 - 0.5 (|de| + |db| + |de + db|), the operations in the reference's order.
template <class V> inline V vabs(V x) { return vmax(x, V::all(0.f) - x); }
template <class V> inline V domain_sim(V e, V b, V ce, V cb) {
  const V de = e - ce, db = b - cb;
  return V::all(1.f) - V::all(0.5f) * ((vabs(de) + vabs(db)) + vabs(de + db));
}

// Pass 1 of pixel(s) x (tile column i): f = K * illum (filtering.apply_kernel), h = the masked
// K_h * history (apply_masked_kernel), alpha = sigmoid * valid, a = sigmoid, into the stage row
// out (planes f RGB, h RGB, alpha, a, stride ws). The softmax's normalisation is applied once to
// the sums, sum(e_j x_j) / sum(e_j), instead of to each weight (one division instead of k^2; a
// rounding difference, as are the sums' FMAs), and the history's sum(w_j valid_j) >= 1e-6 clamp
// becomes sum(e_j valid_j) >= 1e-6 sum(e_j), the same test. Taps in the reference's row-major
// order.
//
// With SH (NetworkConfig.shrink_detail / shrink_coarse, filtering.input_variance): also the
// filtered result's noise variance var_F = var_in * sum_j w_j^2 (plane 9), var_in from the
// accumulated moments (fx: 1 / n and relstd of the tile) or, where 1 / n >= ONE_SAMPLE_INV_N, the
// variance of the luminance under the kernel about the centre's l_c, sum_j w_j (l_j - l_c)^2 - (lum(f) - l_c)^2;
// a = sigmoid alone (plane 7)
// and a_gain (plane 10).
//
// With BX (the shrinkage towards the box mean, NetworkConfig.shrink_box; needs SH): also the
// edge-stopped box mean T = sum_j s_j x_j / max(sum_j s_j, 1e-12) of the input over the same k x k taps,
// s_j = clamp(n_j . n, 0, 1)^64 exp(-|z_j - z| / (sigma_z max(|z|, 1e-4) d_j)) [* the domain similarity]
// (filtering.edge_stopped_box_mean; d_j the tap's Chebyshev distance, at least 1), and planes 0-2 get
// T + g (f - T) instead of f, g = E^2 / (E^2 + lambda_t var_F + 1e-12) of E = lum(f - T), var_F that
// of f itself (plane 9; MultiScaleDenoiser._shrink_box); T first capped per channel at max(f, U), U the
// tile's box_cap * max(expm1(coarse), 0) (fx planes 2-4) or, at the coarsest scale, box_cap * the centre's input.
template <class V, bool D, bool SH, bool BX>
inline void stage_pixels(const CombineSetup& S, const float* L, int i, int x, const float* const* irow, int64_t wp,
                         const float* const* hrow, int64_t wq, float* out, int64_t ws, const float* ag,
                         const float* fx) {
  V m = V::load(L + i);
  for (int j = 1; j < S.K2; ++j) m = vmax(m, V::load(L + j * kTile + i));
  V s = V::all(0.f), sd = s, a0 = s, a1 = s, a2 = s, ce = s, cb = s, sq = s, sl2 = s;
  V bs = s, b0 = s, b1 = s, b2 = s;   // with BX: the box's sum of s_j and of s_j x_j
  V lc = s;   // with SH: the centre's luminance (the spread sum_j w_j (l_j - l_c)^2 is taken about it)
  if constexpr (SH) lc = V::load(irow[S.r] + S.lum * wp + S.r + x);
  V gx = s, gy = s, gz = s, gd = s, giz = s;   // with BX: the centre's normal, depth and 1 / (sigma_z |z|)
  if constexpr (BX) {
    const float* g = irow[S.r] + S.geo * wp + S.r + x;
    gx = V::load(g);
    gy = V::load(g + wp);
    gz = sqrt_v(vmax(V::all(1.f) - gx * gx - gy * gy, V::all(0.f)));
    gd = V::load(g + 2 * wp);
    giz = V::all(S.inv_sz) / vmax(vabs(gd), V::all(1e-4f));
  }
  if constexpr (D) {   // the centre pixel's domain (filtering.apply_domain_kernel)
    ce = V::load(irow[S.r] + 3 * wp + S.r + x);
    cb = V::load(irow[S.r] + 4 * wp + S.r + x);
  }
  for (int dy = 0; dy < S.k; ++dy) {
    const float* p = irow[dy] + x;   // padded column x + dx - r + r
    const float* l = L + dy * S.k * kTile + i;
    for (int dx = 0; dx < S.k; ++dx) {
      V e = exp_neg_v(V::load(l + dx * kTile) - m);
      s = s + e;
      const V x0 = V::load(p + dx), x1 = V::load(p + wp + dx), x2 = V::load(p + 2 * wp + dx);
      V sim = V::all(1.f);
      if constexpr (D) {
        sim = domain_sim(V::load(p + 3 * wp + dx), V::load(p + 4 * wp + dx), ce, cb);
        e = e * sim;
        sd = sd + e;
      }
      if constexpr (BX) {   // the edge-stopping weight of the tap
        const float* g = p + S.geo * wp + dx;
        const V tx = V::load(g), ty = V::load(g + wp);
        const V tz = sqrt_v(vmax(V::all(1.f) - tx * tx - ty * ty, V::all(0.f)));
        V wn = vmin(vmax(fma_(tz, gz, fma_(ty, gy, tx * gx)), V::all(0.f)), V::all(1.f));   // clamp(n_j . n, 0, 1)
        for (int q = 0; q < kBoxNormalSquarings; ++q) wn = wn * wn;   // ^64
        const float inv_d = 1.f / static_cast<float>(vmax(vmax(dy - S.r, S.r - dy), vmax(vmax(dx - S.r, S.r - dx), 1)));
        const V wz = exp_neg_v(V::all(0.f) - vabs(V::load(g + 2 * wp) - gd) * giz * V::all(inv_d));
        const V sb = sim * (wn * wz);
        bs = bs + sb;
        b0 = fma_(sb, x0, b0);
        b1 = fma_(sb, x1, b1);
        b2 = fma_(sb, x2, b2);
      }
      a0 = fma_(e, x0, a0);
      a1 = fma_(e, x1, a1);
      a2 = fma_(e, x2, a2);
      if constexpr (SH) {
        sq = fma_(e, e, sq);
        const V dl = V::load(p + S.lum * wp + dx) - lc;
        sl2 = fma_(e, dl * dl, sl2);
      }
    }
  }
  // with the domain: sum(e s x) / max(sum(e s), 1e-12 sum(e)), apply_domain_kernel's clamp
  const V inv = D ? V::all(1.f) / vmax(sd, V::all(1e-12f) * s) : V::all(1.f) / s;
  const V f0 = a0 * inv, f1 = a1 * inv, f2 = a2 * inv;
  if constexpr (!BX) {
    f0.store(out + x);
    f1.store(out + ws + x);
    f2.store(out + 2 * ws + x);
  }
  if constexpr (SH) {
    const V inv_n = V::load(fx + i), one = V::all(1.f);
    const V rl = V::load(fx + kTile + i) * lc;   // relstd * the centre's luminance
    const V nclamp = V::all(0.f) - vmax(V::all(0.f) - vmax(inv_n, V::all(S.inv_nmax)), V::all(-1.f));   // clamp(1/n, 1/n_max, 1)
    const V temporal = rl * rl * nclamp * V::all(S.var_scale);
    const V fl = luma_v(f0, f1, f2);
    const V fc = fl - lc;
    const V spatial = vmax(sl2 * inv - fc * fc, V::all(0.f));   // sum_j w_j (l_j - l_c)^2 - (lum(f) - l_c)^2
    const V var_in = select_ge(inv_n, V::all(0.999f), spatial, temporal);
    const V var_f = var_in * (sq * inv * inv);
    var_f.store(out + 9 * ws + x);
    if constexpr (BX) {   // T + g (f - T), the box mean's sum clamped like apply_domain_kernel's
      const V ib = V::all(1.f) / vmax(bs, V::all(1e-12f));
      // the cap U (filtering.BOX_CAP): the tile's box_cap * max(expm1(coarse), 0), or box_cap * the centre's input
      const float* u = S.has_coarse ? fx + 2 * kTile + i : irow[S.r] + S.r + x;
      const int64_t us = S.has_coarse ? kTile : wp;
      const V uk = V::all(S.has_coarse ? 1.f : S.box_cap);
      const V u0 = uk * V::load(u), u1 = uk * V::load(u + us), u2 = uk * V::load(u + 2 * us);
      const V t0 = vmin(b0 * ib, vmax(f0, u0)), t1 = vmin(b1 * ib, vmax(f1, u1)), t2 = vmin(b2 * ib, vmax(f2, u2));
      if (S.has_geo) {   // the kernel's own f, which caps the geometry-aware coarse term (combine_finish)
        f0.store(out + 11 * ws + x);
        f1.store(out + 12 * ws + x);
        f2.store(out + 13 * ws + x);
      }
      const V d0 = f0 - t0, d1 = f1 - t1, d2 = f2 - t2;
      const V e = luma_v(d0, d1, d2), e2 = e * e;
      const V g = e2 / (e2 + V::all(S.lam_t) * var_f + V::all(1e-12f));
      fma_(g, d0, t0).store(out + x);
      fma_(g, d1, t1).store(out + ws + x);
      fma_(g, d2, t2).store(out + 2 * ws + x);
    }
    (ag != nullptr ? V::load(ag + x) : one).store(out + 10 * ws + x);
  }
  const float* Lh = L + S.K2 * kTile + i;
  V mh = V::load(Lh);
  for (int j = 1; j < S.KH2; ++j) mh = vmax(mh, V::load(Lh + j * kTile));
  V sh = V::all(0.f), n0 = sh, n1 = sh, n2 = sh, den = sh;
  for (int dy = 0; dy < S.kh; ++dy) {
    const float* p = hrow[dy] + x;
    const float* l = Lh + dy * S.kh * kTile;
    for (int dx = 0; dx < S.kh; ++dx) {
      V e = exp_neg_v(V::load(l + dx * kTile) - mh);
      sh = sh + e;
      // with the domain e s: the valid mask still counts once (in den and in hist * valid)
      if constexpr (D) e = e * domain_sim(V::load(p + 4 * wq + dx), V::load(p + 5 * wq + dx), ce, cb);
      n0 = fma_(e, V::load(p + dx), n0);
      n1 = fma_(e, V::load(p + wq + dx), n1);
      n2 = fma_(e, V::load(p + 2 * wq + dx), n2);
      den = fma_(e, V::load(p + 3 * wq + dx), den);
    }
  }
  const V d = vmax(den, V::all(1e-6f) * sh);
  (n0 / d).store(out + 3 * ws + x);
  (n1 / d).store(out + 4 * ws + x);
  (n2 / d).store(out + 5 * ws + x);
  const V valid = V::load(hrow[S.rh] + 3 * wq + S.rh + x);
  (sigmoid_v(V::load(L + (S.n2 + 1) * kTile + i)) * valid).store(out + 6 * ws + x);
  const V a = sigmoid_v(V::load(L + S.n2 * kTile + i));
  (ag != nullptr && !SH ? a * V::load(ag + x) : a).store(out + 7 * ws + x);
  if (S.band) sigmoid_v(fma_(V::load(L + (S.n2 + 2) * kTile + i), V::all(4.f), V::all(3.f))).store(out + 8 * ws + x);
}

// Pass 1 of the n pixels of the tile at x0 (logits gathered in L): 16, 8, then 1 at a time.
template <bool D, bool SH, bool BX = false>
void stage_tile(const CombineSetup& S, const float* L, int n, int x0, const float* const* irow, const CombineWork& W,
                const float* const* hrow, float* out, const float* ag) {
  const float* fx = W.fx.data();
  int i = 0;
#if defined(__AVX512F__)
  for (; i + 16 <= n; i += 16) stage_pixels<Lane16, D, SH, BX>(S, L, i, x0 + i, irow, W.wp, hrow, W.wq, out, S.w, ag, fx);
#endif
#if defined(__AVX2__) && defined(__FMA__)
  for (; i + 8 <= n; i += 8) stage_pixels<Lane8, D, SH, BX>(S, L, i, x0 + i, irow, W.wp, hrow, W.wq, out, S.w, ag, fx);
#endif
  for (; i < n; ++i) stage_pixels<Lane1, D, SH, BX>(S, L, i, x0 + i, irow, W.wp, hrow, W.wq, out, S.w, ag, fx);
}

// Pass 1 of row y into its stage slot, in tiles of kTile pixels whose logits are first gathered
// into planar form.
void combine_stage(const CombineSetup& S, CombineWork& W, int y) {
  const float* irow[32];
  const float* hrow[32];
  for (int dy = 0; dy < S.k; ++dy) irow[dy] = illum_row(S, W, vmin(S.h - 1, vmax(y + dy - S.r, 0)));
  for (int dy = 0; dy < S.kh; ++dy) hrow[dy] = hist_row(S, W, vmin(S.h - 1, vmax(y + dy - S.rh, 0)));
  float* out = W.stage_row(S, y);
  float* L = W.L.data();
  const float* ag = nullptr;
  if (S.has_again) {
    gather_row(S.again, y, 0, S.w, 0, 1, W.ag.data(), S.w);
    ag = W.ag.data();
  }
  for (int x0 = 0; x0 < S.w; x0 += kTile) {
    const int n = vmin(kTile, S.w - x0);
    gather_row(S.raw, y, x0, n, 0, S.C, L, kTile);
#if defined(__AVX2__)
    if (S.raw.sc == 1 && x0 + kTile < S.w) {   // the next tile's logits (channels-last: one span)
      const char* q = reinterpret_cast<const char*>(S.raw.p + y * S.raw.sy + (x0 + kTile) * S.raw.sx);
      const int64_t bytes = sizeof(float) * vmin<int64_t>(kTile, S.w - x0 - kTile) * S.raw.sx;
      for (int64_t b = 0; b < bytes; b += 64) _mm_prefetch(q + b, _MM_HINT_T0);
    }
#endif
    if (S.shrink) {
      gather_row(S.feat, y, x0, n, 10, 2, W.fx.data(), kTile);   // history.length (1 / n), accum.relstd
      if (S.box && S.has_coarse) {   // the box's cap, box_cap * max(expm1(coarse), 0)
        float* u = W.fx.data() + 2 * kTile;
        gather_row(S.coarse, y, x0, n, 0, 3, u, kTile);
        for (int c = 0; c < 3; ++c)
          for (int j = 0; j < n; ++j) u[c * kTile + j] = S.box_cap * vmax(expm1_(u[c * kTile + j]), 0.f);
      }
      if (S.box && S.has_domain) stage_tile<true, true, true>(S, L, n, x0, irow, W, hrow, out, ag);
      else if (S.box) stage_tile<false, true, true>(S, L, n, x0, irow, W, hrow, out, ag);
      else if (S.has_domain) stage_tile<true, true>(S, L, n, x0, irow, W, hrow, out, ag);
      else stage_tile<false, true>(S, L, n, x0, irow, W, hrow, out, ag);
    } else if (S.has_domain) {
      stage_tile<true, false>(S, L, n, x0, irow, W, hrow, out, ag);
    } else {
      stage_tile<false, false>(S, L, n, x0, irow, W, hrow, out, ag);
    }
  }
}

// down(f) of coarse row ci (pyramid.downsample2x: 2x2 means, the last row / column replicated when
// odd, as the bilinear half-size form 0.5 (0.5 a + 0.5 b) + 0.5 (0.5 c + 0.5 d)), then its columns
// upsampled (pyramid.upsample2x, ATen's order: columns first) into the row's up slot (3, S.w).
void combine_down_up(const CombineSetup& S, CombineWork& W, int ci) {
  const int ya = 2 * ci, yb = vmin(2 * ci + 1, S.h - 1);
  const float* A = W.stage_row(S, ya);
  const float* B = W.stage_row(S, yb);
  const int pairs = S.w / 2;
  float* up = W.up_row(S, ci);
  for (int c = 0; c < 3; ++c) {
    const float* ac = A + static_cast<int64_t>(c) * S.w;
    const float* bc = B + static_cast<int64_t>(c) * S.w;
    float* o = W.down.data() + static_cast<int64_t>(c) * S.wc;
    #pragma omp simd
    for (int x = 0; x < pairs; ++x)
      o[x] = 0.5f * (0.5f * ac[2 * x] + 0.5f * ac[2 * x + 1]) + 0.5f * (0.5f * bc[2 * x] + 0.5f * bc[2 * x + 1]);
    for (int x = pairs; x < S.wc; ++x)
      o[x] = 0.5f * (0.5f * ac[2 * x] + 0.5f * ac[2 * x]) + 0.5f * (0.5f * bc[2 * x] + 0.5f * bc[2 * x]);
  }
  for (int c = 0; c < 3; ++c) upsample_cols(S.cols, W.down.data() + static_cast<int64_t>(c) * S.wc, up + c * S.w);
}

// MultiScaleDenoiser._shrink_gains of row y (stage row st; the coarse row already gathered; u0, u1,
// l0, l1 low_pass's rows and weights): into W.gb the detail band's gain b g_b (g_b alone without
// the band gain) and into W.ga the compositor weight (1 - (1 - a) g_a) a_gain, with
// g = band^2 / (band^2 + lambda var_F + 1e-12) of the luminances of D = f - low_pass(f) and
// E = low_pass(f) - max(expm1(coarse), 0) (filtering.band_shrinkage; 1 where its lambda is 0).
// (noinline, as geo_cap_row: inlined into combine_finish, GCC 12 left its loop scalar, "no vectype")
__attribute__((noinline)) void shrink_gains(const CombineSetup& S, CombineWork& W, const float* st,
                                            const float* u0, const float* u1, float l0, float l1) {
  const int64_t w = S.w;
  const float *f0 = st, *f1 = st + w, *f2 = st + 2 * w;
  const float *sa = st + 7 * w, *sb = st + 8 * w, *var = st + 9 * w, *ag = st + 10 * w;
  const float *c0 = W.coarse.data(), *c1 = c0 + w, *c2 = c0 + 2 * w;
  float *gb = W.gb.data(), *ga = W.ga.data();
  const float lam_b = S.lam_b, lam_a = S.lam_a;
  const float band = flag(S.band);
  #pragma omp simd
  for (int64_t x = 0; x < w; ++x) {
    const float p0 = u0[x] * l0 + u1[x] * l1;
    const float p1 = u0[w + x] * l0 + u1[w + x] * l1;
    const float p2 = u0[2 * w + x] * l0 + u1[2 * w + x] * l1;
    const float d = luma(f0[x] - p0, f1[x] - p1, f2[x] - p2);
    const float e = luma(p0 - vmax(expm1_(c0[x]), 0.f), p1 - vmax(expm1_(c1[x]), 0.f), p2 - vmax(expm1_(c2[x]), 0.f));
    const float d2 = d * d, e2 = e * e;
    const float v = var[x];   // loaded unconditionally, so the selects are if-convertible
    const float g_b = lam_b > 0.f ? d2 / (d2 + lam_b * v + 1e-12f) : 1.f;
    const float g_a = lam_a > 0.f ? e2 / (e2 + lam_a * v + 1e-12f) : 1.f;
    const float b = sb[x];   // loaded unconditionally (a stage plane: always readable)
    gb[x] = on(band) ? b * g_b : g_b;
    ga[x] = (1.f - (1.f - sa[x]) * g_a) * ag[x];
  }
}

// One channel row of the geometry-aware coarse term: cu = log1p(min(J, max(coarse, cap f))), J and
// coarse read as log1p values (cu in place). Its own function, not inlined: inlined into
// combine_finish, GCC 12 left the loop scalar ("no vectype for stmt"), as a function it is vectorised.
__attribute__((noinline)) void geo_cap_row(float* cu, const float* jg, const float* f, float cap, int64_t w) {
  #pragma omp simd
  for (int64_t x = 0; x < w; ++x) {
    const float j = vmax(expm1_(jg[x]), 0.f), k = vmax(expm1_(cu[x]), 0.f), fc = cap * f[x];
    cu[x] = log1p_pos(vmin(j, vmax(k, fc)));
  }
}

// Pass 2 of row y: the compositor max(f - a low_pass(f) + a max(expm1(coarse), 0), 0) (f itself at
// the coarsest scale; with the band gain b = sigmoid(4 logit + 3) minus (1 - b)(f - low_pass(f))
// before the max), the temporal blend c + alpha (h - c) and log1p, into out (3 planes of h x w).
// With has_geo the coarse row becomes min(J, max(coarse, box_cap * f_kernel)) per channel first
// (linear; kept as log1p for the readers), f_kernel the kernel's result before the box step.
void combine_finish(const CombineSetup& S, CombineWork& W, int y, float* out) {
  const int64_t w = S.w, plane = static_cast<int64_t>(S.h) * w;
  const float* st = W.stage_row(S, y);
  const float* alpha = st + 6 * w;
  const float* a = st + 7 * w;
  const float* sb = st + 8 * w;   // b = sigmoid(4 compositor.b + 3), with S.band
  const float *u0 = nullptr, *u1 = nullptr;
  float l0 = 0.f, l1 = 0.f;
  if (S.has_coarse) {
    gather_row(S.coarse, y, 0, S.w, 0, 3, W.coarse.data(), w);
    if (S.has_geo) {
      gather_row(S.cgeo, y, 0, S.w, 0, 3, W.cg.data(), w);
      const int64_t fk = S.box ? 11 * w : 0;   // the kernel's f before the box step, else f
      const float cap = S.box_cap;
      for (int c = 0; c < 3; ++c)
        geo_cap_row(W.coarse.data() + c * w, W.cg.data() + c * w, st + fk + c * w, cap, w);
    }
    const int i0 = S.rows.off[y], i1 = i0 + S.rows.step[y];
    u0 = W.up_row(S, i0);
    u1 = W.up_row(S, i1);
    l0 = S.rows.l0[y];
    l1 = S.rows.l1[y];
  }
  if (S.has_coarse && S.shrink) {
    shrink_gains(S, W, st, u0, u1, l0, l1);
    a = W.ga.data();
    sb = W.gb.data();
  }
  const float band = flag(S.band || (S.has_coarse && S.shrink));
  for (int c = 0; c < 3; ++c) {
    const float* f = st + c * w;
    const float* hv = st + (3 + c) * w;
    float* o = out + c * plane + y * w;
    if (S.has_coarse) {
      const float* cu = W.coarse.data() + c * w;
      const float* t0 = u0 + c * w;
      const float* t1 = u1 + c * w;
      #pragma omp simd
      for (int64_t x = 0; x < w; ++x) {
        const float lp = t0[x] * l0 + t1[x] * l1;
        const float cl = vmax(expm1_(cu[x]), 0.f);
        const float b = sb[x];   // loaded unconditionally (a stage plane: always readable)
        const float drop = on(band) ? (1.f - b) * (f[x] - lp) : 0.f;   // 0: the plain compositor's bits
        const float cv = vmax(f[x] - a[x] * lp + a[x] * cl - drop, 0.f);
        const float rv = cv + alpha[x] * (hv[x] - cv);
        o[x] = log1p_pos(vmax(rv, 0.f));
      }
    } else {
      #pragma omp simd
      for (int64_t x = 0; x < w; ++x) {
        const float cv = f[x];
        const float rv = cv + alpha[x] * (hv[x] - cv);
        o[x] = log1p_pos(vmax(rv, 0.f));
      }
    }
  }
}

}  // namespace

// MultiScaleDenoiser._combine_kernel's result in two passes over rows, per thread over its band
// (at::parallel_for): pass 1 of a row (both kernels, alpha, a) as soon as its input rows are in
// the thread's rings, down(f) of a coarse row once both of its rows are, pass 2 of a row once the
// two coarse rows under it are; a band recomputes pass 1 of the <= 2 rows on each side it shares
// with its neighbours (the compositor's reach), so nothing frame-sized is stored but the output.
//
// raw: (1, k^2 + kh^2 + 2 [+ 1], h, w) UNet output (kernel logits, history kernel logits, a, alpha
// [, b with band_gain]);
// features: (1, C >= 10, h, w) (channels 0-2 and 6-9 are read); coarse_up: (1, 3, h, w) upsampled coarser result, or None / empty at the
// coarsest scale; domain: (1, 2, h, w) surface domain (features.surface_domain at this scale) of a
// network with domain_mask, or None: both kernels' taps weighted by filtering.domain_similarity
// (apply_domain_kernel); a_gain: (1, 1, h, w) factor of the compositor weight a, or None; coarse_geo:
// (1, 3, h, w) log1p of the joint bilateral upsampling of the coarser result (NetworkConfig.coarse_geometry;
// the box's cap still reads coarse_up), or None. Any
// strides (NCHW and channels-last are read fastest); float32. Returns the (1, 3, h, w) NCHW
// log-illumination log1p(result).
torch::Tensor kernel_combine(torch::Tensor raw, torch::Tensor features, c10::optional<torch::Tensor> coarse_up,
                             int64_t k, int64_t kh, bool band_gain, c10::optional<torch::Tensor> domain,
                             c10::optional<torch::Tensor> a_gain, double shrink_detail, double shrink_coarse,
                             double var_scale, double n_max, double shrink_box, double box_depth_sigma,
                             double box_cap, c10::optional<torch::Tensor> coarse_geo) {
  TORCH_CHECK(k >= 1 && k % 2 == 1 && k <= 31 && kh >= 1 && kh % 2 == 1 && kh <= 31,
              "kernel sizes must be odd, 1 .. 31; got ", k, " and ", kh);
  TORCH_CHECK(features.dim() == 4, "features must be (1, C >= 10, h, w), got ", features.sizes());
  const int64_t h = features.size(2), w = features.size(3);
  CombineSetup S;
  S.k = static_cast<int>(k); S.kh = static_cast<int>(kh);
  S.r = S.k / 2; S.rh = S.kh / 2;
  S.band = band_gain;
  S.K2 = S.k * S.k; S.KH2 = S.kh * S.kh; S.n2 = S.K2 + S.KH2; S.C = S.n2 + 2 + (S.band ? 1 : 0);
  S.feat = make_view(features, "features", kFeat, h, w, true);   // 10, or 11 with the history length
  S.raw = make_view(raw, "raw", S.C, h, w, false);
  S.has_coarse = coarse_up.has_value() && coarse_up->defined() && coarse_up->numel() > 0;
  if (S.has_coarse) S.coarse = make_view(*coarse_up, "coarse_up", 3, h, w, false);
  S.has_domain = domain.has_value() && domain->defined();
  if (S.has_domain) {
    S.dom = make_view(*domain, "domain", 2, h, w, false);
    S.ip = 5; S.hp = 6;
  }
  S.has_again = a_gain.has_value() && a_gain->defined();
  TORCH_CHECK(!S.has_again || S.has_coarse, "kernel_combine: a_gain needs coarse_up (the compositor)");
  S.has_geo = coarse_geo.has_value() && coarse_geo->defined();
  TORCH_CHECK(!S.has_geo || S.has_coarse, "kernel_combine: coarse_geo needs coarse_up (the compositor)");
  if (S.has_geo) {
    S.cgeo = make_view(*coarse_geo, "coarse_geo", 3, h, w, false);
    TORCH_CHECK(box_cap >= 0.0, "kernel_combine: box_cap must be >= 0");
    S.box_cap = static_cast<float>(box_cap);
  }
  TORCH_CHECK(shrink_detail >= 0.0 && shrink_coarse >= 0.0 && shrink_box >= 0.0 && var_scale > 0.0
              && n_max > 0.0, "kernel_combine: shrink lambdas must be >= 0, var_scale and n_max > 0");
  S.box = shrink_box > 0.0;
  S.shrink = S.box || (S.has_coarse && (shrink_detail > 0.0 || shrink_coarse > 0.0));
  if (S.shrink) {
    TORCH_CHECK(features.size(1) >= kFeat + 2, "kernel_combine: the band shrinkage reads history.length and "
                "accum.relstd (features 10, 11); got ", features.size(1), " feature channels");
    S.lam_b = static_cast<float>(shrink_detail);
    S.lam_a = static_cast<float>(shrink_coarse);
    S.lam_t = static_cast<float>(shrink_box);
    S.var_scale = static_cast<float>(var_scale);
    S.inv_nmax = static_cast<float>(1.0 / n_max);
    S.lum = S.ip;
    S.ip += 1;
  }
  if (S.box) {
    TORCH_CHECK(box_depth_sigma > 0.0, "kernel_combine: box_depth_sigma must be > 0");
    S.geo = S.ip;
    S.ip += 3;
    S.inv_sz = static_cast<float>(1.0 / box_depth_sigma);
    TORCH_CHECK(box_cap >= 0.0, "kernel_combine: box_cap must be >= 0");
    S.box_cap = static_cast<float>(box_cap);
  }
  if (S.has_again) S.again = make_view(*a_gain, "a_gain", 1, h, w, false);
  auto out = torch::empty({1, 3, h, w}, features.options().memory_format(at::MemoryFormat::Contiguous));
  if (h == 0 || w == 0) return out;
  TORCH_CHECK(h <= INT32_MAX / 2 && w <= INT32_MAX / 2, "kernel_combine: frame too large for 32-bit rows / columns");
  S.h = static_cast<int>(h); S.w = static_cast<int>(w);
  S.hc = (S.h + 1) / 2; S.wc = (S.w + 1) / 2;
  if (S.has_coarse) {
    S.rows = axis_taps(0, S.h, 0, 2, 0.5f, S.hc, 1);
    S.cols = axis_taps(0, S.w, 0, 2, 0.5f, S.wc, 1);
    column_blocks(S.cols);
  }
  float* o = out.data_ptr<float>();
  at::parallel_for(0, h, 16, [&](int64_t begin, int64_t end) {
    CombineWork W(S);
    const int b = static_cast<int>(begin), e = static_cast<int>(end);
    if (!S.has_coarse) {
      for (int y = b; y < e; ++y) {
        combine_stage(S, W, y);
        combine_finish(S, W, y, o);
      }
      return;
    }
    // coarse rows under the band; row y needs coarse rows off[y], off[y] + step[y]
    const int ci_lo = S.rows.off[b], ci_hi = S.rows.off[e - 1] + S.rows.step[e - 1];
    int next = b;
    for (int ci = ci_lo; ci <= ci_hi; ++ci) {
      combine_stage(S, W, 2 * ci);
      if (2 * ci + 1 < S.h) combine_stage(S, W, 2 * ci + 1);
      combine_down_up(S, W, ci);
      while (next < e && S.rows.off[next] + S.rows.step[next] <= ci) combine_finish(S, W, next++, o);
    }
    TORCH_CHECK(next == e, "kernel_combine: rows left unfinished");
  });
  return out;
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

// filtering.joint_bilateral_upsample2x (NetworkConfig.coarse_geometry), returned as log1p(J): the
// coarser result c (log-illumination, (1, 3, hc, wc)) upsampled 2x with each bilinear tap j weighted
// by b_j (s_j + floor), s_j = clamp(n_j . n, 0, 1)^64 exp(-|z_j - (z + gx ox_j + gy oy_j)| /
// (sigma_z max(|z|, 1e-4))) [* domain_similarity], (n_j, z_j) the 2x2 means of the fine features'
// normal.X/Y and depth.Z under coarse pixel j (replicated at an odd edge), (gx, gy) the minmod of the
// fine depth's one-sided differences. One pass over the coarse pixels (their linear value, geometry
// and domain), then one over the fine rows (at::parallel_for). features: (1, C >= guide_channel + 3,
// h, w), normal.X / Y and depth.Z from guide_channel on (3: the network's features; 0: the geometry
// composite's guides, fovden.infer.composite_guides); escaped_bilinear: s_j = 1 where the fine depth is
// <= 0 (the composite's rule: no surface to match), any
// strides; domain: (1, 2, h, w) or None; coarse_domain: (1, 2, hc, wc) or None (then the 2x2 means of
// domain). Returns (1, 3, h, w) NCHW. With gain_out ((1, 1, h, w) contiguous float32) and support_power
// p > 0 it also writes filtering.support_gain (NetworkConfig.coarse_support) of the support
// sum_j b_j s_j: 1 - surf (1 - clamp(support, 0, 1)^p), surf = clamp(1 - e - b, 0, 1) of the fine
// domain (1 without one); p = 0.25, 0.5 and 1 as square roots (std::pow elsewhere).
torch::Tensor joint_bilateral_up(torch::Tensor coarse, torch::Tensor features, c10::optional<torch::Tensor> domain,
                                 c10::optional<torch::Tensor> coarse_domain, double depth_sigma, double floor_w,
                                 int64_t guide_channel, bool escaped_bilinear, double support_power,
                                 c10::optional<torch::Tensor> gain_out) {
  TORCH_CHECK(features.dim() == 4 && coarse.dim() == 4, "joint_bilateral_up: 4-d tensors expected");
  TORCH_CHECK(guide_channel >= 0, "joint_bilateral_up: guide_channel >= 0");
  const int64_t h = features.size(2), w = features.size(3);
  const int64_t hc = (h + 1) / 2, wc = (w + 1) / 2;
  const int g0 = static_cast<int>(guide_channel);   // normal.X, normal.Y, depth.Z at g0, g0 + 1, g0 + 2
  const View F = make_view(features, "features", g0 + 3, h, w, true);
  const View C = make_view(coarse, "coarse", 3, hc, wc, false);
  const bool dom = domain.has_value() && domain->defined();
  View D, DC;
  const bool has_dc = dom && coarse_domain.has_value() && coarse_domain->defined();
  if (dom) D = make_view(*domain, "domain", 2, h, w, false);
  if (has_dc) DC = make_view(*coarse_domain, "coarse_domain", 2, hc, wc, false);
  TORCH_CHECK(depth_sigma > 0.0 && floor_w >= 0.0, "joint_bilateral_up: depth_sigma > 0, floor >= 0");
  auto out = torch::empty({1, 3, h, w}, features.options().memory_format(at::MemoryFormat::Contiguous));
  // filtering.support_gain of the taps' support sum_j b_j s_j (NetworkConfig.coarse_support), written to gain_out
  const bool want_gain = gain_out.has_value() && gain_out->defined();
  float* gp = nullptr;
  if (want_gain) {
    check_plane(*gain_out, "gain_out", 1, h, w);
    TORCH_CHECK(support_power > 0.0, "joint_bilateral_up: support_power > 0 with gain_out");
    gp = gain_out->data_ptr<float>();
  }
  const float sp_pow = static_cast<float>(support_power);
  if (h == 0 || w == 0) return out;
  // coarse planes: linear RGB, nx, ny, nz, z, [domain e, b]
  const int np = dom ? 9 : 7;
  std::vector<float> cp(static_cast<size_t>(np) * hc * wc);
  const int64_t cpl = hc * wc;
  // a coarse pixel's 2x2 block: columns x0 = 2 cx and x1 = min(2 cx + 1, w - 1) (replicated at an odd edge)
  std::vector<int64_t> bx0(wc), bx1(wc);
  for (int64_t cx = 0; cx < wc; ++cx) {
    bx0[cx] = 2 * cx;
    bx1[cx] = std::min<int64_t>(2 * cx + 1, w - 1);
  }
  at::parallel_for(0, hc, 16, [&](int64_t b0, int64_t e0) {
    for (int64_t cy = b0; cy < e0; ++cy) {
      const int64_t y0 = 2 * cy, y1 = std::min<int64_t>(2 * cy + 1, h - 1);
      const int64_t o = cy * wc;
      for (int c = 0; c < 3; ++c) {
        const float* cr = C.p + c * C.sc + cy * C.sy;
        float* dst = cp.data() + c * cpl + o;
        #pragma omp simd
        for (int64_t cx = 0; cx < wc; ++cx) dst[cx] = vmax(expm1_(cr[cx * C.sx]), 0.f);
      }
      // the 2x2 means, as pyramid.downsample2x rounds them: normal.X, normal.Y, depth.Z, [domain e, b]
      auto mean2x2 = [&](const View& v, int c, float* dst) {
        const float* r0 = v.p + c * v.sc + y0 * v.sy;
        const float* r1 = v.p + c * v.sc + y1 * v.sy;
        const int64_t vx = v.sx;
        for (int64_t cx = 0; cx < wc; ++cx) {
          const int64_t a = bx0[cx] * vx, b = bx1[cx] * vx;
          dst[cx] = 0.5f * (0.5f * r0[a] + 0.5f * r0[b]) + 0.5f * (0.5f * r1[a] + 0.5f * r1[b]);
        }
      };
      float* gx = cp.data() + 3 * cpl + o;
      float* gy = cp.data() + 4 * cpl + o;
      float* gz = cp.data() + 5 * cpl + o;
      mean2x2(F, g0, gx);
      mean2x2(F, g0 + 1, gy);
      mean2x2(F, g0 + 2, cp.data() + 6 * cpl + o);
      #pragma omp simd
      for (int64_t cx = 0; cx < wc; ++cx) gz[cx] = std::sqrt(vmax(1.f - gx[cx] * gx[cx] - gy[cx] * gy[cx], 0.f));
      if (dom) {
        for (int q = 0; q < 2; ++q) {
          float* dst = cp.data() + (7 + q) * cpl + o;
          if (has_dc) {
            const float* r = DC.p + q * DC.sc + cy * DC.sy;
            for (int64_t cx = 0; cx < wc; ++cx) dst[cx] = r[cx * DC.sx];
          } else {
            mean2x2(D, q, dst);
          }
        }
      }
    }
  });
  // the bilinear taps per axis (pyramid.upsample2x: src = max((i + 0.5) / 2 - 0.5, 0))
  auto taps = [](int64_t n, int64_t nc, std::vector<int>& t0, std::vector<int>& t1, std::vector<float>& fr) {
    t0.resize(n); t1.resize(n); fr.resize(n);
    for (int64_t i = 0; i < n; ++i) {
      const float src = vmax((static_cast<float>(i) + 0.5f) * 0.5f - 0.5f, 0.f);
      const float f0 = std::floor(src);
      t0[i] = static_cast<int>(f0);
      t1[i] = static_cast<int>(std::min<int64_t>(t0[i] + 1, nc - 1));
      fr[i] = src - f0;
    }
  };
  std::vector<int> ty0, ty1, tx0, tx1;
  std::vector<float> fy, fx;
  taps(h, hc, ty0, ty1, fy);
  taps(w, wc, tx0, tx1, fx);
  const float inv_sigma = static_cast<float>(1.0 / depth_sigma), fl = static_cast<float>(floor_w);
  float* o = out.data_ptr<float>();
  const int64_t plane = h * w;
  at::parallel_for(0, h, 8, [&](int64_t b0, int64_t e0) {
    // the row's fine geometry, then each of the 4 taps over the row in one vectorisable loop
    std::vector<float> rnx(w), rny(w), rnz(w), rz(w), rgx(w), rgy(w), riz(w), rde(w), rdb(w), rox0(w), rox1(w),
        n0(w), n1(w), n2(w), den(w), sup(w);
    std::vector<int> rq0(w), rq1(w);
    for (int64_t x = 0; x < w; ++x) {
      rox0[x] = 2.f * static_cast<float>(tx0[x]) + 0.5f - static_cast<float>(x);
      rox1[x] = 2.f * static_cast<float>(tx1[x]) + 0.5f - static_cast<float>(x);
    }
    std::vector<float> zl(w), zr(w), zu(w), zd(w);   // the depth row's left / right neighbours, the rows above / below
    for (int64_t y = b0; y < e0; ++y) {
      const int64_t ya = std::max<int64_t>(y - 1, 0), yb = std::min<int64_t>(y + 1, h - 1);
      // the row's guide values, one strided load each (features: any strides), then vector loops
      const float* fx0 = F.p + g0 * F.sc + y * F.sy;
      const float* fx1 = fx0 + F.sc;
      const float* fz = fx1 + F.sc;
      const float* fzu = F.p + (g0 + 2) * F.sc + ya * F.sy;
      const float* fzd = F.p + (g0 + 2) * F.sc + yb * F.sy;
      const int64_t sx = F.sx;
      for (int64_t x = 0; x < w; ++x) {
        rnx[x] = fx0[x * sx];
        rny[x] = fx1[x * sx];
        rz[x] = fz[x * sx];
        zu[x] = fzu[x * sx];
        zd[x] = fzd[x * sx];
      }
      zl[0] = rz[0];
      zr[w - 1] = rz[w - 1];
      for (int64_t x = 1; x < w; ++x) zl[x] = rz[x - 1];
      for (int64_t x = 0; x + 1 < w; ++x) zr[x] = rz[x + 1];
      if (dom) {
        for (int64_t x = 0; x < w; ++x) {
          rde[x] = D.p[y * D.sy + x * D.sx];
          rdb[x] = D.p[D.sc + y * D.sy + x * D.sx];
        }
      }
      #pragma omp simd
      for (int64_t x = 0; x < w; ++x) {
        const float nx = rnx[x], ny = rny[x], z = rz[x];
        rnz[x] = std::sqrt(vmax(1.f - nx * nx - ny * ny, 0.f));
        const float a = zr[x] - z, b = z - zl[x], c = zd[x] - z, d = z - zu[x];
        // minmod: the one-sided difference of smaller magnitude, 0 where their signs differ
        rgx[x] = a * b > 0.f ? (std::fabs(a) < std::fabs(b) ? a : b) : 0.f;
        rgy[x] = c * d > 0.f ? (std::fabs(c) < std::fabs(d) ? c : d) : 0.f;
        riz[x] = inv_sigma / vmax(std::fabs(z), 1e-4f);
        n0[x] = n1[x] = n2[x] = den[x] = sup[x] = 0.f;
      }
      const int cyv[2] = {ty0[y], ty1[y]};
      const float wyv[2] = {1.f - fy[y], fy[y]};
      for (int a = 0; a < 2; ++a) {
        const float oy = 2.f * static_cast<float>(cyv[a]) + 0.5f - static_cast<float>(y);
        const int64_t row = static_cast<int64_t>(cyv[a]) * wc;
        for (int bq = 0; bq < 2; ++bq) {
          const int* txv = bq ? tx1.data() : tx0.data();
          const float* oxv = bq ? rox1.data() : rox0.data();
          const float* fxw = fx.data();
          const float wy = wyv[a];
          const float *c0 = cp.data(), *c1 = c0 + cpl, *c2 = c1 + cpl, *c3 = c2 + cpl, *c4 = c3 + cpl,
                      *c5 = c4 + cpl, *c6 = c5 + cpl, *c7 = dom ? c6 + cpl : c6, *c8 = dom ? c7 + cpl : c6;
          const int r32 = static_cast<int>(row);
          const float *pnx = rnx.data(), *pny = rny.data(), *pnz = rnz.data(), *pz = rz.data(), *pgx = rgx.data(),
                      *pgy = rgy.data(), *piz = riz.data(), *pde = rde.data(), *pdb = rdb.data();
          float *q0 = n0.data(), *q1 = n1.data(), *q2 = n2.data(), *qd = den.data(), *qs = sup.data();
          const int wi = static_cast<int>(w);
          const float domf = flag(dom), esc_bil = flag(escaped_bilinear), right = flag(bq != 0);
          #pragma omp simd
          for (int x = 0; x < wi; ++x) {
            const int q = r32 + txv[x];
            const float fw = fxw[x];
            const float wx = on(right) ? fw : 1.f - fw;
            float wn = vmin(vmax(c5[q] * pnz[x] + (c4[q] * pny[x] + c3[q] * pnx[x]), 0.f), 1.f);
            for (int k = 0; k < kBoxNormalSquarings; ++k) wn = wn * wn;
            const float pred = pz[x] + pgx[x] * oxv[x] + pgy[x] * oy;
            float sj = wn * exp_neg(-std::fabs(c6[q] - pred) * piz[x]);
            const float e = c7[q] - pde[x], bb = c8[q] - pdb[x];
            const float ds = 1.f - 0.5f * ((std::fabs(e) + std::fabs(bb)) + std::fabs(e + bb));
            sj = on(domf) ? sj * ds : sj;
            sj = (on(esc_bil) & !(pz[x] > 0.f)) ? 1.f : sj;   // an escaped pixel: bilinear
            const float b = wy * wx;
            const float wj = b * (sj + fl);
            q0[x] += wj * c0[q];
            q1[x] += wj * c1[q];
            q2[x] += wj * c2[q];
            qd[x] += wj;
            qs[x] += b * sj;
          }
        }
      }
      float* o0 = o + y * w;
      float* o1 = o0 + plane;
      float* o2 = o1 + plane;
      #pragma omp simd
      for (int64_t x = 0; x < w; ++x) {
        const float inv = 1.f / den[x];
        o0[x] = log1p_pos(n0[x] * inv);
        o1[x] = log1p_pos(n1[x] * inv);
        o2[x] = log1p_pos(n2[x] * inv);
      }
      if (gp) {   // g = 1 - surf (1 - clamp(support, 0, 1)^p), surf = clamp(1 - e - b, 0, 1) (1 without a domain)
        float* go = gp + y * w;
        for (int64_t x = 0; x < w; ++x) {
          const float c = vmin(vmax(sup[x], 0.f), 1.f);
          const float g = sp_pow == 0.25f ? std::sqrt(std::sqrt(c)) : sp_pow == 0.5f ? std::sqrt(c)
                          : sp_pow == 1.f ? c : std::pow(c, sp_pow);
          const float surf = dom ? vmin(vmax(1.f - rde[x] - rdb[x], 0.f), 1.f) : 1.f;
          go[x] = 1.f - surf * (1.f - g);
        }
      }
    }
  });
  return out;
}

// fovden.infer.composite_guides at one scale, in one pass over the frame: (1, 5, h_i, w_i)
// [normal.X, normal.Y, depth / depth_scale, escaped, blank] of scale `level` (1 = the frame), the
// 2x2-mean pyramid (pyramid.downsample2x, replicating an odd last row / column at every level) of
// the full-resolution values, escaped = depth <= 0, blank = a hit whose albedo is below blank_thresh
// in every channel (features.surface_domain). The nested means are separable: along each axis a
// scale-i pixel reads 2^(i-1) frame columns (repeated where an odd level replicated one) with weight
// 2^(1-i) each (built by composing the levels' clamped index pairs), so no level in between is written.
torch::Tensor composite_guide(torch::Tensor albedo, torch::Tensor normal, torch::Tensor depth, double depth_scale,
                              int64_t level, double blank_thresh) {
  TORCH_CHECK(level >= 1 && level <= 8, "composite_guide: level in 1..8, got ", level);
  const int64_t H = depth.size(2), W = depth.size(3);
  check_plane(albedo, "albedo", 3, H, W);
  check_plane(normal, "normal", 3, H, W);
  check_plane(depth, "depth", 1, H, W);
  // per axis: the frame indices each scale-i index averages (2^(i-1) of them, equal weights)
  auto axis = [level](int64_t n, int64_t& ni) {
    std::vector<std::vector<int64_t>> idx(static_cast<size_t>(n));
    for (int64_t i = 0; i < n; ++i) idx[i] = {i};
    int64_t cur = n;
    for (int64_t l = 1; l < level; ++l) {
      const int64_t nxt = (cur + 1) / 2;
      std::vector<std::vector<int64_t>> out(static_cast<size_t>(nxt));
      for (int64_t j = 0; j < nxt; ++j) {
        const int64_t a = 2 * j, b = std::min<int64_t>(2 * j + 1, cur - 1);
        out[j] = idx[a];
        out[j].insert(out[j].end(), idx[b].begin(), idx[b].end());
      }
      idx.swap(out);
      cur = nxt;
    }
    ni = cur;
    return idx;
  };
  int64_t hi = 0, wi = 0;
  const auto ry = axis(H, hi), rx = axis(W, wi);
  auto out = torch::empty({1, 5, hi, wi}, depth.options());
  const float* al = albedo.data_ptr<float>();
  const float* nr = normal.data_ptr<float>();
  const float* dp = depth.data_ptr<float>();
  float* o = out.data_ptr<float>();
  const int64_t plane = H * W, oplane = hi * wi;
  const float inv_s = static_cast<float>(1.0 / depth_scale), bt = static_cast<float>(blank_thresh);
  const float wgt = 1.f / static_cast<float>(ry[0].size() * rx[0].size());
  at::parallel_for(0, hi, 4, [&](int64_t b0, int64_t e0) {
    std::vector<float> acc(5 * static_cast<size_t>(W));   // the block rows' column sums, per value
    for (int64_t y = b0; y < e0; ++y) {
      std::fill(acc.begin(), acc.end(), 0.f);
      for (int64_t fy : ry[y]) {
        const int64_t row = fy * W;
        const float *a0 = al + row, *a1 = al + plane + row, *a2 = al + 2 * plane + row;
        const float *n0 = nr + row, *n1 = nr + plane + row, *d = dp + row;
        float *s0 = acc.data(), *s1 = s0 + W, *s2 = s1 + W, *s3 = s2 + W, *s4 = s3 + W;
        #pragma omp simd
        for (int64_t x = 0; x < W; ++x) {
          const bool esc = d[x] <= 0.f;   // features.surface_domain
          const bool blank = !esc & (a0[x] < bt) & (a1[x] < bt) & (a2[x] < bt);
          s0[x] += n0[x];
          s1[x] += n1[x];
          s2[x] += d[x] * inv_s;
          s3[x] += esc ? 1.f : 0.f;
          s4[x] += blank ? 1.f : 0.f;
        }
      }
      for (int c = 0; c < 5; ++c) {
        const float* sc = acc.data() + c * W;
        float* oc = o + c * oplane + y * wi;
        for (int64_t x = 0; x < wi; ++x) {
          float v = 0.f;
          for (int64_t fx : rx[x]) v += sc[fx];
          oc[x] = v * wgt;
        }
      }
    }
  });
  return out;
}

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.doc() = "fovden fused CPU kernels (see fused.cpp)";
  m.def("prepare", &prepare, py::arg("color"), py::arg("albedo"), py::arg("normal"), py::arg("depth"),
        py::arg("motion"), py::arg("prev"), py::arg("prev_depth_scale"), py::arg("depth_scale"), py::arg("eps"),
        py::arg("depth_tol"), py::arg("normal_cos"), py::arg("boxes"), py::arg("compress"), py::arg("n_max"),
        py::arg("per_scale"), py::arg("prev_acc") = py::none(), py::arg("acc_out") = py::none(),
        py::arg("alpha_min") = 0.0, py::arg("moments") = false, py::arg("blank_thresh") = 0.0,
        py::arg("blank_rule") = false, py::arg("domain") = false, py::arg("color_scale") = 1.0,
        py::arg("guide_levels") = std::vector<int64_t>{},
        "warp + validity + (accumulation +) features + pyramid + log compression (+ the composite's guides), one pass");
  m.def("composite_finish", &composite_finish, py::arg("radiance"), py::arg("state"), py::arg("base"),
        py::arg("base_scale"), py::arg("finer"), py::arg("boxes"), py::arg("scales"), py::arg("regions"),
        py::arg("radii"), py::arg("bands"), py::arg("gaze_x"), py::arg("gaze_y"), py::arg("albedo"),
        py::arg("normal"), py::arg("depth"), py::arg("eps"), py::arg("depth_scale"), py::arg("length"),
        py::arg("blank_thresh"), py::arg("out_scale"), py::arg("escaped_color") = py::none(),
        py::arg("color_scale") = 1.0, py::arg("escaped_last") = false, py::arg("blank_acc") = py::none(),
        "coarse-to-fine composite, expm1, re-modulation, history packing");
  m.def("kernel_combine", &kernel_combine, py::arg("raw"), py::arg("features"), py::arg("coarse_up"),
        py::arg("k"), py::arg("kh"), py::arg("band_gain") = false, py::arg("domain") = py::none(),
        py::arg("a_gain") = py::none(), py::arg("shrink_detail") = 0.0, py::arg("shrink_coarse") = 0.0,
        py::arg("var_scale") = 1.0, py::arg("n_max") = 9.0, py::arg("shrink_box") = 0.0,
        py::arg("box_depth_sigma") = 0.05, py::arg("box_cap") = 2.0, py::arg("coarse_geo") = py::none(),
        "MultiScaleDenoiser._combine_kernel's result (kernel prediction), two passes");
  m.def("joint_bilateral_up", &joint_bilateral_up, py::arg("coarse"), py::arg("features"),
        py::arg("domain") = py::none(), py::arg("coarse_domain") = py::none(), py::arg("depth_sigma") = 0.05,
        py::arg("floor") = 1e-4, py::arg("guide_channel") = 3, py::arg("escaped_bilinear") = false,
        py::arg("support_power") = 0.0, py::arg("gain_out") = py::none(),
        "filtering.joint_bilateral_upsample2x as log1p(J), two passes (and filtering.support_gain into gain_out)");
  m.def("composite_guide", &composite_guide, py::arg("albedo"), py::arg("normal"), py::arg("depth"),
        py::arg("depth_scale"), py::arg("level"), py::arg("blank_thresh"),
        "infer.composite_guides at one scale, one pass over the frame");
  m.def("depth_scale", &depth_scale, "mean depth of the pixels that hit (features.frame_depth_scale)");
  m.def("log1p_pos", &log1p_pos_tensor, "log1p(max(x, 0)) as the kernels compute it");
  m.def("expm1", &expm1_tensor, "expm1(x) as the kernels compute it");
}
