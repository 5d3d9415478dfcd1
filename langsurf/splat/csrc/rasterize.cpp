// CPU Gaussian rasterizer: forward and hand-written backward, from the 3D parameters to the images and back.
//
// Mirrors langsurf/splat/_torch_impl.py (project, rasterize, _composite) and sh.py (eval_sh) step by step;
// the semantics are documented in rasterize.py. Phases:
//   1. project      per chunk of 1024 Gaussians, the input value checks (ValueProblem), then 16 Gaussians per
//                   step (one per lane of a VF; double: one at a time, same code): EWA projection,
//                   SH colour, normal, plane distance, tile rectangle
//   2. sort + bin   visible Gaussians by camera z (radix sort, stable: ties by index), then per-tile id lists
//                   filled in depth order (parallel over runs of the sorted Gaussians, each with its cursors)
//   3. rasterize    per 16x16 tile (parallel, dynamic; with 2 threads each takes one half of the image,
//                   TwoEndedQueue), as 16 blocks of 4x4 pixels (TileFrame): the tile's Gaussians copied into a
//                   contiguous array, and per-block lists of those whose alpha >= 1/255 ellipse meets a pixel of
//                   the block (blocks_hit); a block is one VF (one AVX-512 register, two AVX2 ones, four SSE2 or
//                   NEON ones), composited branch-free, then its features blended in registers; the outputs of a
//                   run of tiles in a tile row are buffered and copied out row by row (OutputBand); images are
//                   planar [channels, H, W]
//   backward: the same tiles back to front (per Gaussian, the blocks it meets as the forward found them, kept per
//   Gaussian-tile pair in 16 bits; its gradient sums in registers), the upstream gradients read with their
//   strides, per-thread gradient buffers (no atomics), then per Gaussian (16 per step) the backward of the
//   projection, SH and geometry down to means, quats, scales, opacities, colours.
// Parallel phases run on a small sleeping thread pool (ThreadPool), not OpenMP.
// Memory is O(pixels + Gaussians + Gaussian-tile pairs x 6 bytes), plus per thread O(one tile's Gaussians).
// Templated on float and double; the double path exists for gradcheck and exact comparisons in tests.
// Set LANGSURF_RASTER_PROFILE=1 to print per-phase times to stderr.

#include <torch/extension.h>

#include <ATen/Parallel.h>
#if defined(__AVX__)
#include <immintrin.h>
#endif
#include <pthread.h>

#include <algorithm>
#include <atomic>
#include <chrono>
#include <cmath>
#include <condition_variable>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <functional>
#include <limits>
#include <mutex>
#include <optional>
#include <thread>
#include <type_traits>
#include <vector>

#if !defined(LANGSURF_TILE) || !defined(LANGSURF_ALPHA_MIN) || !defined(LANGSURF_ALPHA_MAX) || \
    !defined(LANGSURF_T_MIN) || !defined(LANGSURF_EPS2D) || !defined(LANGSURF_CLIP_MARGIN)
#error "build through langsurf/splat/kernels.py: it passes the constants of langsurf/splat/constants.py"
#endif

namespace {

// Shared with the Python code, defined once in langsurf/splat/constants.py.
constexpr int TILE = LANGSURF_TILE;
constexpr double ALPHA_MIN = LANGSURF_ALPHA_MIN;
constexpr double ALPHA_MAX = LANGSURF_ALPHA_MAX;
constexpr double T_MIN = LANGSURF_T_MIN;
constexpr double DILATION = LANGSURF_EPS2D;
constexpr double CLIP_MARGIN = LANGSURF_CLIP_MARGIN;
constexpr int GEOM = 8;  // per-Gaussian record: mx, my, conic A, B, C, opacity, ey (with margin), ey^2
constexpr int GRAD_GEOM = 6;  // per-Gaussian screen-space gradient: mx, my, A, B, C, opacity
constexpr double P_FLOOR = 1e-20;  // far below T_MIN, far above the denormals
constexpr double LOG2E = 1.4426950408889634;
// Floor of the exponent in base 2 (e^-30): alpha below it is < 1/255 anyway, and clamping avoids denormals.
constexpr double EXP2_FLOOR = -30.0 * LOG2E;

constexpr double SH_C0 = 0.28209479177387814;
constexpr double SH_C1 = 0.4886025119029199;
constexpr double SH_C2[5] = {1.0925484305920792, -1.0925484305920792, 0.31539156525252005, -1.0925484305920792,
                             0.5462742152960396};
constexpr double SH_C3[7] = {-0.5900435899266435, 2.890611442640554, -0.4570457994644658, 0.3731763325901154,
                             -0.4570457994644658, 1.445305721320277, -0.5900435899266435};

// A block of 4x4 pixels, or 16 Gaussians in the projection, is one VF<S> of 16 lanes. Where one vector register
// holds 16 lanes (float on AVX-512) VF is a GCC vector. Elsewhere (AVX2: 8 floats, SSE2 and NEON: 4) it is a Split,
// an array of register-wide GCC vectors with the same arithmetic: g++ (12) keeps a GCC vector wider than the
// registers in memory and lowers its comparisons and selects lane by lane, with a branch per lane: on AVX2 the
// kernel ran ~6x slower than with Split. Comparisons and selects of vectors go through lt, le, gt, ge and sel (a
// class cannot overload ?:), on scalars they are the plain operators. Masks (VM) are 0 / -1 per lane. No
// intrinsics are needed; those below are shortcuts guarded by the target's macros.
#if defined(__AVX512F__)
constexpr int REG_BYTES = 64;
#elif defined(__AVX__)
constexpr int REG_BYTES = 32;
#else
constexpr int REG_BYTES = 16;  // SSE2, NEON
#endif
template <typename E>
struct Reg {
  typedef E V __attribute__((vector_size(REG_BYTES)));
};
template <typename X>
using Elem = std::remove_cv_t<std::remove_reference_t<decltype(std::declval<X>()[0])>>;

template <typename R, int K>  // R: a register-wide GCC vector
struct Split {
  R p[K];
  using E = Elem<R>;
  // Copies register by register: g++'s own copy of the array moves it through general registers 8 bytes at a time.
  Split() = default;
  Split(const Split& o) {
    for (int k = 0; k < K; ++k) p[k] = o.p[k];
  }
  Split& operator=(const Split& o) {
    for (int k = 0; k < K; ++k) p[k] = o.p[k];
    return *this;
  }
  // GCC vector types alias their element type, so the lanes can be addressed as an array.
  E& operator[](int l) { return reinterpret_cast<E*>(p)[l]; }
  E operator[](int l) const { return reinterpret_cast<const E*>(p)[l]; }
};
template <typename X>
struct SplitInfo {
  static constexpr bool split = false;
  static constexpr int K = 1;
};
template <typename R, int K_>
struct SplitInfo<Split<R, K_>> {
  static constexpr bool split = true;
  static constexpr int K = K_;
};
template <typename X>
constexpr bool is_split = SplitInfo<X>::split;

// Register k of x (x itself if it is one register).
template <typename X>
inline auto reg(const X& x, int k) {
  if constexpr (is_split<X>)
    return x.p[k];
  else
    return x;
}
// op(x...) register by register; the x and the result R are vectors of one shape (a register or a Split).
template <typename R, typename Op, typename... X>
inline R by_register(Op op, const X&... x) {
  if constexpr (is_split<R>) {
    R r;
#pragma GCC unroll 8
    for (int k = 0; k < SplitInfo<R>::K; ++k) r.p[k] = op(reg(x, k)...);
    return r;
  } else {
    return op(x...);
  }
}

#define LANGSURF_SPLIT_OPERATOR(op)                                                                    \
  template <typename R, int K>                                                                        \
  inline Split<R, K> operator op(const Split<R, K>& a, const Split<R, K>& b) {                        \
    return by_register<Split<R, K>>([](R x, R y) { return x op y; }, a, b);                           \
  }                                                                                                   \
  template <typename R, int K>                                                                        \
  inline Split<R, K> operator op(const Split<R, K>& a, Elem<R> b) {                                   \
    return by_register<Split<R, K>>([b](R x) { return x op b; }, a);                                  \
  }                                                                                                   \
  template <typename R, int K>                                                                        \
  inline Split<R, K> operator op(Elem<R> a, const Split<R, K>& b) {                                   \
    return by_register<Split<R, K>>([a](R y) { return a op y; }, b);                                  \
  }                                                                                                   \
  template <typename R, int K, typename B>                                                            \
  inline Split<R, K>& operator op##=(Split<R, K>& a, const B& b) {                                    \
    return a = a op b;                                                                                \
  }
LANGSURF_SPLIT_OPERATOR(+)
LANGSURF_SPLIT_OPERATOR(-)
LANGSURF_SPLIT_OPERATOR(*)
LANGSURF_SPLIT_OPERATOR(/)
LANGSURF_SPLIT_OPERATOR(&)
LANGSURF_SPLIT_OPERATOR(|)
LANGSURF_SPLIT_OPERATOR(<<)
LANGSURF_SPLIT_OPERATOR(>>)
#undef LANGSURF_SPLIT_OPERATOR
template <typename R, int K>
inline Split<R, K> operator-(const Split<R, K>& a) {
  return by_register<Split<R, K>>([](R x) { return -x; }, a);
}
template <typename R, int K>
inline Split<R, K> operator~(const Split<R, K>& a) {
  return by_register<Split<R, K>>([](R x) { return ~x; }, a);
}

template <typename V>
struct MaskOfT {
  using type = decltype(std::declval<V>() < std::declval<V>());
};
template <typename R, int K>
struct MaskOfT<Split<R, K>> {
  using type = Split<decltype(std::declval<R>() < std::declval<R>()), K>;
};

template <typename S>
struct Lanes {
  static constexpr int K = TILE * static_cast<int>(sizeof(S)) / REG_BYTES;
  using V = std::conditional_t<K == 1, typename Reg<S>::V, Split<typename Reg<S>::V, K>>;
  using M = typename MaskOfT<V>::type;
};
template <typename S>
using VF = typename Lanes<S>::V;
template <typename S>
using VM = typename Lanes<S>::M;

// A comparison of two vectors, a vector and a scalar (broadcast), or two scalars (bool).
template <typename A, typename B, typename Op>
inline auto compare(const A& a, const B& b, Op op) {
  if constexpr (std::is_arithmetic_v<A> && std::is_arithmetic_v<B>)
    return op(a, b);
  else if constexpr (std::is_arithmetic_v<A>)
    return compare(B{} + static_cast<Elem<B>>(a), b, op);
  else if constexpr (std::is_arithmetic_v<B>)
    return compare(a, A{} + static_cast<Elem<A>>(b), op);
  else
    return by_register<typename MaskOfT<A>::type>(op, a, b);
}
template <typename A, typename B>
inline auto lt(const A& a, const B& b) {
  return compare(a, b, std::less<>());
}
template <typename A, typename B>
inline auto le(const A& a, const B& b) {
  return compare(a, b, std::less_equal<>());
}
template <typename A, typename B>
inline auto gt(const A& a, const B& b) {
  return compare(a, b, std::greater<>());
}
template <typename A, typename B>
inline auto ge(const A& a, const B& b) {
  return compare(a, b, std::greater_equal<>());
}

// m ? a : b, lane by lane for a mask vector m, or for a bool.
template <typename M, typename T>
inline T sel(const M& m, const T& a, const T& b) {
  if constexpr (std::is_same_v<M, bool>)
    return m ? a : b;
  else
    return by_register<T>([](auto mm, auto x, auto y) { return mm ? x : y; }, m, a, b);
}

// 2^t for t in [EXP2_FLOOR, 0]: 2^n * p(f), p a degree-5 fit of 2^f on [-0.5, 0.5] (relative error < 3e-7 in
// float). The scaling by 2^n is one vscalefps where AVX-512 has it, else built from the exponent bits. One
// register at a time.
template <typename R>
inline R vexp2_register(R t) {
#if defined(__AVX512F__)
  const R n = reinterpret_cast<R>(
      _mm512_roundscale_ps(reinterpret_cast<__m512>(t), _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC));
#else
  const R n = (t + 12582912.0f) - 12582912.0f;  // round to nearest (no -ffast-math, so not folded)
#endif
  const R f = t - n;
  R p = f * 1.3276431e-3f + 9.6755410e-3f;
  p = p * f + 5.5507135e-2f;
  p = p * f + 2.4022120e-1f;
  p = p * f + 6.9314694e-1f;
  p = p * f + 1.0000001f;
#if defined(__AVX512F__)
  return reinterpret_cast<R>(_mm512_scalef_ps(reinterpret_cast<__m512>(p), reinterpret_cast<__m512>(n)));
#else
  using I = decltype(t < t);
  const I bits = (__builtin_convertvector(n, I) + 127) << 23;
  return p * reinterpret_cast<R>(bits);
#endif
}
inline VF<float> vexp2(VF<float> t) {
  return by_register<VF<float>>([](auto x) { return vexp2_register(x); }, t);
}
inline VF<double> vexp2(VF<double> t) {
  VF<double> r;
  for (int l = 0; l < TILE; ++l) r[l] = std::exp2(t[l]);
  return r;
}

// A Gaussian's exponent in base 2, log2(e) * power = qa dx^2 + qb dx dy + qc dy^2 with (dx, dy) = pixel - mean,
// evaluated as (qa dx + qb dy) dx + qc dy^2 on a 4x4 block of pixels (one per lane). The forward and the backward
// both evaluate it through this, so both see the same alphas.
template <typename S>
struct Quadratic {
  S qa, qb, qc;
  static Quadratic of_conic(S A, S B, S Cc) { return {S(-0.5 * LOG2E) * A, S(-LOG2E) * B, S(-0.5 * LOG2E) * Cc}; }
  VF<S> eval(const VF<S>& dx, const VF<S>& dy) const {
    const VF<S> b = qb * dy, c = qc * (dy * dy);
    return (qa * dx + b) * dx + c;
  }
};

// Lane-wise max and min of finite values (and a scalar): one instruction where AVX has it (vmaxps returns its
// first operand iff it is the greater); the portable select is two (compare, blend), since without -ffast-math it
// must also order NaNs.
template <typename S>
inline VF<S> vmax(VF<S> a, S b) {
#if defined(__AVX512F__)
  if constexpr (std::is_same_v<S, float>)
    return reinterpret_cast<VF<float>>(_mm512_max_ps(reinterpret_cast<__m512>(a), _mm512_set1_ps(b)));
#elif defined(__AVX__)
  if constexpr (std::is_same_v<S, float>)
    return by_register<VF<float>>([b](auto x) { return decltype(x)(_mm256_max_ps(__m256(x), _mm256_set1_ps(b))); }, a);
#endif
  return sel(gt(a, b), a, VF<S>{} + b);
}
template <typename S>
inline VF<S> vmin(VF<S> a, S b) {
#if defined(__AVX512F__)
  if constexpr (std::is_same_v<S, float>)
    return reinterpret_cast<VF<float>>(_mm512_min_ps(reinterpret_cast<__m512>(a), _mm512_set1_ps(b)));
#elif defined(__AVX__)
  if constexpr (std::is_same_v<S, float>)
    return by_register<VF<float>>([b](auto x) { return decltype(x)(_mm256_min_ps(__m256(x), _mm256_set1_ps(b))); }, a);
#endif
  return sel(lt(a, b), a, VF<S>{} + b);
}

// 1 / x for x in [0.01, 1]: AVX-512's 14-bit estimate plus one Newton step (float rounding), or AVX's 12-bit one
// plus one step (relative error ~2e-7), where the target has them; a division takes the divider ~8 cycles per
// vector, and the backward does one per Gaussian per block.
inline VF<float> vrecip(VF<float> x) {
#if defined(__AVX512F__)
  const VF<float> r = reinterpret_cast<VF<float>>(_mm512_rcp14_ps(reinterpret_cast<__m512>(x)));
  return r * (2.0f - x * r);
#elif defined(__AVX__)
  return by_register<VF<float>>([](auto y) {
    const decltype(y) r = reinterpret_cast<decltype(y)>(_mm256_rcp_ps(reinterpret_cast<__m256>(y)));
    return r * (2.0f - y * r);
  }, x);
#else
  return 1.0f / x;
#endif
}
inline VF<double> vrecip(VF<double> x) { return 1.0 / x; }

template <typename V>
inline bool any_lane(V m) {
#if defined(__AVX512F__)
  if constexpr (sizeof(V) == 64) {  // one zmm register: a mask test instead of moving the lanes out
    const __m512i v = reinterpret_cast<__m512i>(m);
    return _mm512_test_epi32_mask(v, v) != 0;
  }
#elif defined(__AVX__)
  if constexpr (is_split<V> && sizeof(reg(m, 0)) == 32) {
    auto any = reg(m, 0);
    for (int k = 1; k < SplitInfo<V>::K; ++k) any |= reg(m, k);
    const __m256i v = reinterpret_cast<__m256i>(any);
    return !_mm256_testz_si256(v, v);
  }
#endif
  uint64_t words[sizeof(V) / 8];
  std::memcpy(words, &m, sizeof(V));
  uint64_t any = 0;
  for (uint64_t w : words) any |= w;
  return any != 0;
}

// Bit l set iff lane l of the mask is set.
template <typename M>
inline uint32_t lane_bits(M m) {
#if defined(__AVX512F__)
  if constexpr (sizeof(M) == 64 && sizeof(m[0]) == 4) return _mm512_movepi32_mask(reinterpret_cast<__m512i>(m));
#elif defined(__AVX__)
  if constexpr (is_split<M> && sizeof(m[0]) == 4 && SplitInfo<M>::K == 2)
    return static_cast<uint32_t>(_mm256_movemask_ps(reinterpret_cast<__m256>(reg(m, 0)))) |
           static_cast<uint32_t>(_mm256_movemask_ps(reinterpret_cast<__m256>(reg(m, 1)))) << 8;
#endif
  uint32_t bits = 0;
  for (int l = 0; l < TILE; ++l) bits |= static_cast<uint32_t>(m[l] != 0) << l;
  return bits;
}

// Lane-wise square root, truncation toward zero to integers, and OR of all lanes.
template <typename S>
inline VF<S> vsqrt(VF<S> x) {
#if defined(__AVX512F__)
  if constexpr (std::is_same_v<S, float>) return reinterpret_cast<VF<float>>(_mm512_sqrt_ps(reinterpret_cast<__m512>(x)));
#elif defined(__AVX__)
  if constexpr (std::is_same_v<S, float>)
    return by_register<VF<float>>([](auto y) { return decltype(y)(_mm256_sqrt_ps(__m256(y))); }, x);
#endif
  VF<S> r;
  for (int l = 0; l < TILE; ++l) r[l] = std::sqrt(x[l]);
  return r;
}
template <typename S>
inline VM<S> vtrunc(VF<S> x) {
  using I = decltype(reg(VM<S>{}, 0));
  return by_register<VM<S>>([](auto y) { return __builtin_convertvector(y, I); }, x);
}
template <typename M>
inline uint32_t or_lanes(M m) {
#if defined(__AVX512F__)
  if constexpr (sizeof(M) == 64 && !is_split<M> && sizeof(m[0]) == 4)
    return static_cast<uint32_t>(_mm512_reduce_or_epi32(reinterpret_cast<__m512i>(m)));
#endif
  auto r = reg(m, 0);
  for (int k = 1; k < SplitInfo<M>::K; ++k) r |= reg(m, k);
  uint32_t bits = 0;
  for (size_t l = 0; l < sizeof(r) / sizeof(r[0]); ++l) bits |= static_cast<uint32_t>(r[l]);
  return bits;
}

// A tile's pixels as 16 blocks of 4x4, one VF each: block b covers columns 4 (b % 4) .. +3 and rows 4 (b / 4) .. +3
// of the tile, its lane l the pixel (l % 4, l / 4) of the block. On the benchmark scene a Gaussian's footprint
// meets a third fewer 4x4 blocks than 16x1 rows (229k block hits against 356k row hits at 30k Gaussians,
// 320x240), and a hit costs only a few more vector operations (the exponent's dy is per lane, not per row).
constexpr int BLOCK = 4;
template <typename S>
struct TileFrame {
  int x0 = 0, y0 = 0, tw = 0, th = 0;
  VF<S> px[TILE], py[TILE];  // per block: the pixel centres of its lanes
  VM<S> inside[TILE];  // per block: its lanes inside the image
  int bw[TILE], bh[TILE];  // per block: its columns and rows inside the image (0 if none)
  VF<S> centre_y;  // lane r: the pixel centre y of row r of the tile
  VF<S> rowv, lane_u, lane_v;  // lane l: l, l % 4 and l / 4
  VM<S> row_shift;  // lane r: 4 (r / 4), where row r's bits go in a mask of blocks

  TileFrame() {
    for (int l = 0; l < TILE; ++l) {
      rowv[l] = S(l), lane_u[l] = S(l % BLOCK), lane_v[l] = S(l / BLOCK);
      row_shift[l] = BLOCK * (l / BLOCK);
    }
  }
  // Whole vectors only: setting lanes one at a time through memory stalls on every read of the vector after.
  void set(int x0_, int y0_, int tw_, int th_) {
    x0 = x0_, y0 = y0_, tw = tw_, th = th_;
    for (int b = 0; b < TILE; ++b) {
      const int bx = BLOCK * (b % BLOCK), by = BLOCK * (b / BLOCK);
      bw[b] = std::max(0, std::min(BLOCK, tw - bx)), bh[b] = std::max(0, std::min(BLOCK, th - by));
      px[b] = lane_u + (S(x0 + bx) + S(0.5)), py[b] = lane_v + (S(y0 + by) + S(0.5));
      inside[b] = lt(lane_u, S(bw[b])) & lt(lane_v, S(bh[b]));
    }
    centre_y = rowv + (S(y0) + S(0.5));
  }
  // Offset of block b's top-left pixel in an [H, W] image.
  int64_t offset(int b, int W) const {
    return static_cast<int64_t>(y0 + BLOCK * (b / BLOCK)) * W + x0 + BLOCK * (b % BLOCK);
  }
};

// Bit b set iff block b of the tile holds a pixel centre on a row within ey of the centre of the Gaussian g (a GEOM
// record), on the tile's rows below th, and on its ellipse's chord of that row, widened by a small margin: only
// blocks without any alpha >= 1/255 are left out (and blocks right of the image may be set). The rows are done 16 at
// once (one per lane): a row's chord gives the first and last column of blocks it meets, as 4 bits, which go to the
// row's row of blocks; the rows' bits are OR-ed together.
template <typename S>
inline uint32_t blocks_hit(const S* g, const TileFrame<S>& tf) {
  using V = VF<S>;
  using I = VM<S>;
  using E = Elem<I>;
  const S mx = g[0], my = g[1], A = g[2], B = g[3], Cc = g[4], ey = g[6], ey2 = g[7];
  const S cy = my - S(tf.y0);
  const V dy = tf.centre_y - my;
  const V half2 = (ey2 - dy * dy) * ((A * Cc - B * B) / (A * A));  // the chord's squared half-width
  const I rows = ge(tf.rowv, cy - ey - S(0.5)) & le(tf.rowv, cy + ey - S(0.5)) & lt(tf.rowv, S(tf.th)) &
                 ge(half2, S(-1e-4));
  const V half = vsqrt<S>(vmax(half2 * S(1.0002) + S(1e-4), S(0))) + S(1e-2);
  const V u = mx - (B / A) * dy - S(tf.x0);  // the chord's centre, in columns of the tile
  // Block column q's pixel centres span [4 q + 0.5, 4 q + 3.5]: it meets [u - half, u + half] iff
  // ceil((u - half - 3.5) / 4) <= q <= floor((u + half - 0.5) / 4). Clamped to the columns 0..3 (and one beyond),
  // and offset by 8 so that truncation is floor.
  const V lo = vmin(vmax((u - half - S(3.5)) * S(0.25), S(0)), S(4));
  const V hi = vmin(vmax((u + half - S(0.5)) * S(0.25), S(-1)), S(3));
  const I first = E(8) - vtrunc<S>(S(8) - lo), last = vtrunc<S>(hi + S(8)) - E(8);
  const I columns = (I{} + E(0xF)) << first & (I{} + E(0xF)) >> (E(3) - last);  // bits first .. last
  return or_lanes((columns & rows) << tf.row_shift);
}

// Lane sums of 16 vectors at once: out[i] = sum of the lanes of v[i]. Four rounds of pairwise shuffles and
// adds (45 vector operations instead of 16 x 15 scalar adds); __builtin_shuffle is generic GCC.
template <typename S>
inline VF<S> transpose_sum(const VF<S>* v) {
  using V = VF<S>;
  if constexpr (is_split<V>) {
    V out;
#if defined(__AVX__)
    if constexpr (std::is_same_v<S, float> && SplitInfo<V>::K == 2) {
      // The two halves of each row added, then each group of 8 rows reduced by horizontal adds: hadd(hadd(q0, q1),
      // hadd(q2, q3)) holds the sums of q0..q3 over their low 4 lanes in its low half, over the high 4 in its high.
      __m256 q[TILE];
      for (int i = 0; i < TILE; ++i) q[i] = reinterpret_cast<__m256>(v[i].p[0] + v[i].p[1]);
      for (int h = 0; h < 2; ++h) {
        const __m256* g = q + 8 * h;
        const __m256 b0 = _mm256_hadd_ps(_mm256_hadd_ps(g[0], g[1]), _mm256_hadd_ps(g[2], g[3]));
        const __m256 b1 = _mm256_hadd_ps(_mm256_hadd_ps(g[4], g[5]), _mm256_hadd_ps(g[6], g[7]));
        out.p[h] = reinterpret_cast<decltype(out.p[h] + 0)>(
            _mm256_add_ps(_mm256_permute2f128_ps(b0, b1, 0x20), _mm256_permute2f128_ps(b0, b1, 0x31)));
      }
      return out;
    }
#endif
    for (int i = 0; i < TILE; ++i) {
      auto part = reg(v[i], 0);
      for (int k = 1; k < SplitInfo<V>::K; ++k) part += reg(v[i], k);
      S sum = 0;
      for (size_t l = 0; l < sizeof(part) / sizeof(S); ++l) sum += part[l];
      out[i] = sum;
    }
    return out;
  } else {
#if defined(__AVX512F__)
    if constexpr (std::is_same_v<S, float>) {
      // Round k adds lanes l and l ^ (8 >> k) of pairs of vectors, keeping x's sums where that bit of l is 0 and y's
      // where it is 1: a blend (any of two ports) and a two-source permute (the one shuffle port) per output, half
      // the shuffles of two permutes. Lane l of the last round holds the sum of v[bit-reversal of l].
      const __m512i swap[4] = {
          _mm512_setr_epi32(8, 9, 10, 11, 12, 13, 14, 15, 16, 17, 18, 19, 20, 21, 22, 23),
          _mm512_setr_epi32(4, 5, 6, 7, 16, 17, 18, 19, 12, 13, 14, 15, 24, 25, 26, 27),
          _mm512_setr_epi32(2, 3, 16, 17, 6, 7, 20, 21, 10, 11, 24, 25, 14, 15, 28, 29),
          _mm512_setr_epi32(1, 16, 3, 18, 5, 20, 7, 22, 9, 24, 11, 26, 13, 28, 15, 30)};
      constexpr __mmask16 high[4] = {0xFF00, 0xF0F0, 0xCCCC, 0xAAAA};
      __m512 x[TILE];
      for (int i = 0; i < TILE; ++i) x[i] = reinterpret_cast<__m512>(v[i]);
#pragma GCC unroll 4
      for (int k = 0, n = TILE; k < 4; ++k, n /= 2)
#pragma GCC unroll 8
        for (int i = 0; i < n / 2; ++i)
          x[i] = _mm512_add_ps(_mm512_mask_blend_ps(high[k], x[2 * i], x[2 * i + 1]),
                               _mm512_permutex2var_ps(x[2 * i], swap[k], x[2 * i + 1]));
      const __m512i bit_reversal = _mm512_setr_epi32(0, 8, 4, 12, 2, 10, 6, 14, 1, 9, 5, 13, 3, 11, 7, 15);
      return reinterpret_cast<V>(_mm512_permutexvar_ps(bit_reversal, x[0]));
    }
#endif
    using Mk = VM<S>;
    static_assert(TILE == 16, "the shuffle masks assume 16 lanes");
    const Mk lo1 = {0, 1, 2, 3, 4, 5, 6, 7, 16, 17, 18, 19, 20, 21, 22, 23};
    const Mk hi1 = lo1 + 8;
    const Mk lo2 = {0, 1, 2, 3, 8, 9, 10, 11, 16, 17, 18, 19, 24, 25, 26, 27};
    const Mk hi2 = lo2 + 4;
    const Mk lo3 = {0, 1, 4, 5, 8, 9, 12, 13, 16, 17, 20, 21, 24, 25, 28, 29};
    const Mk hi3 = lo3 + 2;
    const Mk lo4 = {0, 2, 4, 6, 8, 10, 12, 14, 16, 18, 20, 22, 24, 26, 28, 30};
    const Mk hi4 = lo4 + 1;
    V a[8], b[4], c[2];
    for (int i = 0; i < 8; ++i) a[i] = __builtin_shuffle(v[2 * i], v[2 * i + 1], lo1) + __builtin_shuffle(v[2 * i], v[2 * i + 1], hi1);
    for (int i = 0; i < 4; ++i) b[i] = __builtin_shuffle(a[2 * i], a[2 * i + 1], lo2) + __builtin_shuffle(a[2 * i], a[2 * i + 1], hi2);
    for (int i = 0; i < 2; ++i) c[i] = __builtin_shuffle(b[2 * i], b[2 * i + 1], lo3) + __builtin_shuffle(b[2 * i], b[2 * i + 1], hi3);
    return __builtin_shuffle(c[0], c[1], lo4) + __builtin_shuffle(c[0], c[1], hi4);
  }
}

#if defined(__AVX__)
// In place, r[c][l] <- r[l][c] for 8 ymm registers of 8 floats: interleave pairs, then quadruples within each
// 128-bit half, then swap the halves.
inline void transpose8(__m256* r) {
  __m256 t[8], u[8];
  for (int i = 0; i < 4; ++i) {
    t[2 * i] = _mm256_unpacklo_ps(r[2 * i], r[2 * i + 1]);
    t[2 * i + 1] = _mm256_unpackhi_ps(r[2 * i], r[2 * i + 1]);
  }
  for (int i = 0; i < 2; ++i) {
    u[4 * i] = _mm256_shuffle_ps(t[4 * i], t[4 * i + 2], _MM_SHUFFLE(1, 0, 1, 0));
    u[4 * i + 1] = _mm256_shuffle_ps(t[4 * i], t[4 * i + 2], _MM_SHUFFLE(3, 2, 3, 2));
    u[4 * i + 2] = _mm256_shuffle_ps(t[4 * i + 1], t[4 * i + 3], _MM_SHUFFLE(1, 0, 1, 0));
    u[4 * i + 3] = _mm256_shuffle_ps(t[4 * i + 1], t[4 * i + 3], _MM_SHUFFLE(3, 2, 3, 2));
  }
  for (int i = 0; i < 4; ++i) {
    r[i] = _mm256_permute2f128_ps(u[i], u[i + 4], 0x20);
    r[i + 4] = _mm256_permute2f128_ps(u[i], u[i + 4], 0x31);
  }
}
#endif

// In place, v[c][l] <- v[l][c] for 16 vectors of 16 floats: four rounds, round k swapping bit k of the vector
// index with bit k of the lane index (two-source shuffles, one instruction each on AVX-512).
inline void transpose16(VF<float>* v) {
#if defined(__AVX__) && !defined(__AVX512F__)  // VF is two ymm registers: four 8x8 blocks, the off-diagonal swapped
  __m256 b[2][2][8];  // [row block][column block][row in block]
  for (int a = 0; a < 2; ++a)
    for (int c = 0; c < 2; ++c)
      for (int i = 0; i < 8; ++i) b[a][c][i] = reinterpret_cast<__m256>(v[8 * a + i].p[c]);
  for (int a = 0; a < 2; ++a)
    for (int c = 0; c < 2; ++c) {
      transpose8(b[a][c]);
      for (int i = 0; i < 8; ++i) v[8 * c + i].p[a] = reinterpret_cast<decltype(v[0].p[0] + 0)>(b[a][c][i]);
    }
#elif !defined(__AVX512F__)  // VF is a Split: through memory
  float t[TILE][TILE];
  std::memcpy(t, v, sizeof(t));
  for (int r = 0; r < TILE; ++r)
    for (int c = 0; c < TILE; ++c) v[c][r] = t[r][c];
#else
  using Mk = VM<float>;
  static_assert(TILE == 16, "the shuffle masks assume 16 lanes");
  const Mk lo[4] = {{0, 16, 2, 18, 4, 20, 6, 22, 8, 24, 10, 26, 12, 28, 14, 30},
                    {0, 1, 16, 17, 4, 5, 20, 21, 8, 9, 24, 25, 12, 13, 28, 29},
                    {0, 1, 2, 3, 16, 17, 18, 19, 8, 9, 10, 11, 24, 25, 26, 27},
                    {0, 1, 2, 3, 4, 5, 6, 7, 16, 17, 18, 19, 20, 21, 22, 23}};
  const Mk hi[4] = {{1, 17, 3, 19, 5, 21, 7, 23, 9, 25, 11, 27, 13, 29, 15, 31},
                    {2, 3, 18, 19, 6, 7, 22, 23, 10, 11, 26, 27, 14, 15, 30, 31},
                    {4, 5, 6, 7, 20, 21, 22, 23, 12, 13, 14, 15, 28, 29, 30, 31},
                    {8, 9, 10, 11, 12, 13, 14, 15, 24, 25, 26, 27, 28, 29, 30, 31}};
#pragma GCC unroll 4
  for (int k = 0; k < 4; ++k)
#pragma GCC unroll 16
    for (int r = 0; r < 16; ++r) {
      if (r & (1 << k)) continue;
      const VF<float> a = v[r], b = v[r | (1 << k)];
      v[r] = __builtin_shuffle(a, b, lo[k]);
      v[r | (1 << k)] = __builtin_shuffle(a, b, hi[k]);
    }
#endif
}

// All 16 lanes from/to memory one register at a time: g++ may copy a Split in 16-byte pieces, and a register-wide
// load of data just stored in pieces waits for the stores (store forwarding fails).
template <typename S>
inline VF<S> load_vf(const S* src) {
  using R = decltype(reg(VF<S>{}, 0));
  VF<S> v;
  for (int k = 0; k < SplitInfo<VF<S>>::K; ++k) {
    R r;
    std::memcpy(&r, src + k * (sizeof(R) / sizeof(S)), sizeof(R));
    if constexpr (is_split<VF<S>>)
      v.p[k] = r;
    else
      v = r;
  }
  return v;
}
template <typename S>
inline void store_vf(S* dst, const VF<S>& v) {
  for (int k = 0; k < SplitInfo<VF<S>>::K; ++k) {
    const auto r = reg(v, k);
    std::memcpy(dst + k * (sizeof(r) / sizeof(S)), &r, sizeof(r));
  }
}

bool profiling() {
  static const bool on = [] {
    const char* v = std::getenv("LANGSURF_RASTER_PROFILE");
    return v != nullptr && v[0] != '\0' && v[0] != '0';
  }();
  return on;
}

struct Timer {
  using clock = std::chrono::steady_clock;
  clock::time_point t0 = clock::now();
  std::vector<std::pair<const char*, double>> laps;
  void lap(const char* name) {
    if (!profiling()) return;
    auto t = clock::now();
    laps.emplace_back(name, std::chrono::duration<double, std::milli>(t - t0).count());
    t0 = t;
  }
  void report(const char* what) const {
    if (!profiling()) return;
    std::fprintf(stderr, "[langsurf raster %s]", what);
    for (auto& l : laps) std::fprintf(stderr, " %s %.3f ms", l.first, l.second);
    std::fprintf(stderr, "\n");
  }
};

// A small thread pool whose idle workers sleep on a condition variable after a spin of 50 us. OpenMP's spinning
// barriers (far longer spins) were measured to waste the other core on this shared 2-core machine (2 threads ran
// 4x slower than 1 under load).
// A worker that has not started by the time the caller finished its part is not waited for (under load a
// sleeping thread can take milliseconds to be scheduled): jobs therefore hand out work dynamically, so the
// caller alone can do all of it, and they must not rely on every thread id running.
class ThreadPool {
 public:
  // Runs fn(t) on up to nt threads (the caller is t = 0, always run); returns when every started one finished.
  void run(int nt, const std::function<void(int)>& fn) {
    if (nt <= 1) {
      fn(0);
      return;
    }
    std::unique_lock<std::mutex> lk(m_);
    while (static_cast<int>(threads_.size()) < nt - 1) {
      const int id = static_cast<int>(threads_.size()) + 1;
      threads_.emplace_back([this, id] { worker(id); });
    }
    job_ = &fn;
    active_ = nt;
    open_ = true;
    started_ = 0;
    finished_.store(0);
    generation_.fetch_add(1);
    lk.unlock();
    start_.notify_all();
    fn(0);
    lk.lock();
    open_ = false;  // late workers skip this job; started_ is final now
    const int started = started_;
    lk.unlock();
    spin_until([&] { return finished_.load(std::memory_order_acquire) == started; });
    lk.lock();
    done_.wait(lk, [&] { return finished_.load() == started; });
  }

 private:
  // A worker that has just finished, and a caller whose part is done, spin this long before they sleep: the
  // kernel's phases follow each other within microseconds, and a sleeping thread can take far longer to wake
  // (after torch's own threads had run, the caller did 60% of a forward's tiles before the worker started).
  static constexpr auto SPIN = std::chrono::microseconds(50);
  template <typename Done>
  static void spin_until(Done done) {
    const auto t0 = std::chrono::steady_clock::now();
    while (!done() && std::chrono::steady_clock::now() - t0 < SPIN) {
#if defined(__x86_64__) || defined(__i386__)
      __builtin_ia32_pause();
#endif
    }
  }
  void worker(int id) {
    uint64_t seen = 0;
    for (;;) {
      spin_until([&] { return generation_.load(std::memory_order_acquire) != seen; });
      std::unique_lock<std::mutex> lk(m_);
      start_.wait(lk, [&] { return generation_.load() != seen && id < active_; });
      seen = generation_.load();
      if (!open_) continue;
      ++started_;
      const std::function<void(int)>* job = job_;
      lk.unlock();
      (*job)(id);
      lk.lock();
      finished_.fetch_add(1, std::memory_order_release);
      done_.notify_one();
    }
  }
  std::vector<std::thread> threads_;
  std::mutex m_;
  std::condition_variable start_, done_;
  const std::function<void(int)>* job_ = nullptr;
  std::atomic<uint64_t> generation_{0};
  int active_ = 0, started_ = 0;
  std::atomic<int> finished_{0};
  bool open_ = false;
};

ThreadPool* pool_ptr = nullptr;

// Leaked on purpose (workers never exit); a forked child gets a fresh pool, its parent's workers do not exist there.
ThreadPool& pool() {
  static bool once = [] {
    pthread_atfork(nullptr, nullptr, [] { pool_ptr = new ThreadPool(); });
    return true;
  }();
  (void)once;
  if (pool_ptr == nullptr) pool_ptr = new ThreadPool();
  return *pool_ptr;
}

// Calls fn(t, item) for every item in [0, n), each exactly once, handed out one at a time to the threads.
template <typename Fn>
void parallel_items(int nt, int64_t n, Fn&& fn) {
  std::atomic<int64_t> next{0};
  pool().run(nt, [&](int t) {
    for (int64_t item; (item = next.fetch_add(1, std::memory_order_relaxed)) < n;) fn(t, item);
  });
}

// Calls fn(begin, end) over [0, n) in chunks of `chunk` items, dynamically distributed.
template <typename Fn>
void parallel_chunks(int nt, int64_t n, int64_t chunk, Fn&& fn) {
  parallel_items(nt, (n + chunk - 1) / chunk, [&](int, int64_t c) { fn(c * chunk, std::min(n, (c + 1) * chunk)); });
}

// Hands out the items [0, n), each exactly once: even threads take them from the front, odd ones from the back.
// With 2 threads each walks its own contiguous half of the tiles: neighbouring tiles share most of their
// Gaussians, so those records stay in that core's caches, and in the backward most Gaussians' gradient rows are
// written by one thread only (the sum over the threads' buffers then reads one row). Either thread can still do
// every item if the other starts late.
class TwoEndedQueue {
 public:
  explicit TwoEndedQueue(int64_t n) : n_(n), back_(n) {}
  bool next(int t, int64_t& item) {
    if (claimed_.fetch_add(1, std::memory_order_relaxed) >= n_) return false;
    // The claims succeed at most n times in all, so the front's items and the back's never meet.
    item = t % 2 == 0 ? front_.fetch_add(1, std::memory_order_relaxed) : back_.fetch_sub(1, std::memory_order_relaxed) - 1;
    return true;
  }

 private:
  const int64_t n_;
  std::atomic<int64_t> claimed_{0}, front_{0}, back_;
};

template <typename S>
struct Camera {
  S R[9], t[3], fx, fy, cx, cy, near, far, campos[3];
  int W, H, tiles_x, tiles_y;
  S lim_x_pos, lim_x_neg, lim_y_pos, lim_y_neg;

  Camera(const torch::Tensor& viewmat, const torch::Tensor& K, int64_t width, int64_t height, double near_,
         double far_) {
    auto v = viewmat.to(torch::kDouble).contiguous();
    auto k = K.to(torch::kDouble).contiguous();
    const double* vp = v.data_ptr<double>();
    const double* kp = k.data_ptr<double>();
    for (int i = 0; i < 3; ++i) {
      for (int j = 0; j < 3; ++j) R[3 * i + j] = static_cast<S>(vp[4 * i + j]);
      t[i] = static_cast<S>(vp[4 * i + 3]);
    }
    for (int i = 0; i < 3; ++i) campos[i] = -(R[i] * t[0] + R[3 + i] * t[1] + R[6 + i] * t[2]);
    fx = static_cast<S>(kp[0]);
    fy = static_cast<S>(kp[4]);
    cx = static_cast<S>(kp[2]);
    cy = static_cast<S>(kp[5]);
    W = static_cast<int>(width);
    H = static_cast<int>(height);
    near = static_cast<S>(near_);
    far = static_cast<S>(far_);
    tiles_x = (W + TILE - 1) / TILE;
    tiles_y = (H + TILE - 1) / TILE;
    lim_x_pos = (S(W) - cx) / fx + S(CLIP_MARGIN) * (S(0.5) * S(W) / fx);
    lim_x_neg = cx / fx + S(CLIP_MARGIN) * (S(0.5) * S(W) / fx);
    lim_y_pos = (S(H) - cy) / fy + S(CLIP_MARGIN) * (S(0.5) * S(H) / fy);
    lim_y_neg = cy / fy + S(CLIP_MARGIN) * (S(0.5) * S(H) / fy);
  }
};

// Inputs of one call, as raw pointers.
template <typename S>
struct Params {
  const S *means, *quats, *scales, *opac, *colors, *channels, *background;
  int64_t N;
  int C, K, sh_degree, F;  // F = 3 + C + 5 blended features: rgb, channels, depth, normal (3), plane distance
};

// The projection and its backward are written once for a number type T: a scalar S (one Gaussian at a time;
// the double path for gradcheck) or VF<float> (16 Gaussians per call, one per lane). Conditions are masks and
// selects instead of branches, so every lane runs the same instructions; culled lanes compute garbage that
// the callers never read.
template <typename T>
struct Num {
  using S = T;
  using M = bool;
  static constexpr int L = 1;
};
template <>
struct Num<VF<float>> {
  using S = float;
  using M = VM<float>;
  static constexpr int L = TILE;
};
template <typename T>
using MaskT = typename Num<T>::M;

template <typename T>
inline T splat(typename Num<T>::S s) {
  if constexpr (Num<T>::L == 1)
    return s;
  else
    return T{} + s;
}
inline bool not_(bool m) { return !m; }
inline VM<float> not_(VM<float> m) { return ~m; }
template <typename T>
inline T min_(T a, T b) {  // std::min's semantics: b if b < a, else a
  return sel(lt(b, a), b, a);
}
template <typename T>
inline T max_(T a, T b) {  // std::max's semantics: b if a < b, else a
  return sel(lt(a, b), b, a);
}
template <typename T, typename Fn>
inline T per_lane(T x, Fn fn) {
  if constexpr (Num<T>::L == 1) {
    return fn(x);
  } else {
    T r;
    for (int l = 0; l < TILE; ++l) r[l] = fn(x[l]);
    return r;
  }
}
template <typename T>
inline T sqrt_(T x) {
  if constexpr (std::is_same_v<T, VF<float>>)
    return vsqrt<float>(x);
  else
    return std::sqrt(x);
}
template <typename T>
inline T ceil_(T x) {
#if defined(__AVX__) && !defined(__AVX512F__)
  if constexpr (std::is_same_v<T, VF<float>>)
    return by_register<T>([](auto y) { return decltype(y)(_mm256_ceil_ps(__m256(y))); }, x);
#endif
  return per_lane(x, [](auto v) { return std::ceil(v); });
}
template <typename T>
inline T log_(T x) {
  return per_lane(x, [](auto v) { return std::log(v); });
}
template <typename T>
inline auto lane(T x, int l) {
  if constexpr (Num<T>::L == 1)
    return x;
  else
    return x[l];
}
// A mask as one bool per lane (reading lanes out of a mask vector one by one stalls on every read).
inline void mask_lanes(bool m, bool* out) { out[0] = m; }
inline void mask_lanes(VM<float> m, bool* out) {
  int32_t v[TILE];
  std::memcpy(v, &m, sizeof(v));
  for (int l = 0; l < TILE; ++l) out[l] = v[l] != 0;
}

// Lanes l < n of T from base[(i0 + l) * stride + offset]; the other lanes repeat lane 0 (finite values).
template <typename T>
inline T gather(const typename Num<T>::S* base, int64_t i0, int n, int64_t stride, int offset) {
  if constexpr (Num<T>::L == 1) {
    return base[i0 * stride + offset];
  } else {
    const float* p = base + i0 * stride + offset;
#if defined(__AVX512F__)
    // One gather instruction; built lane by lane, GCC moves the whole vector through memory per lane.
    if (stride * (TILE - 1) < (int64_t(1) << 31) / 4) {
      __m512i idx = _mm512_mullo_epi32(_mm512_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15),
                                       _mm512_set1_epi32(static_cast<int>(stride)));
      const __mmask16 valid = static_cast<__mmask16>((1u << n) - 1);
      idx = _mm512_maskz_mov_epi32(valid, idx);  // lanes >= n read lane 0
      return reinterpret_cast<T>(_mm512_i32gather_ps(idx, p, 4));
    }
#elif defined(__AVX2__)
    // Two gathers; built lane by lane, each lane is a store and the vector load that follows stalls on them.
    if (stride * (TILE - 1) < (int64_t(1) << 31) / 4) {
      T v;
      const __m256i lanes = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
      for (int k = 0; k < 2; ++k) {
        const __m256i l = _mm256_add_epi32(lanes, _mm256_set1_epi32(8 * k));
        const __m256i valid = _mm256_cmpgt_epi32(_mm256_set1_epi32(n), l);
        const __m256i idx = _mm256_and_si256(valid, _mm256_mullo_epi32(l, _mm256_set1_epi32(static_cast<int>(stride))));
        v.p[k] = reinterpret_cast<decltype(v.p[0] + 0)>(_mm256_i32gather_ps(p, idx, 4));
      }
      return v;
    }
#endif
    float lanes[TILE];
    for (int l = 0; l < TILE; ++l) lanes[l] = p[(l < n ? l : 0) * stride];
    T v;
    std::memcpy(&v, lanes, sizeof(v));
    return v;
  }
}

template <typename T>
inline void quat_to_rot(const T* q, T* Rq, T& inv_norm) {
  const T n2 = q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3];
  inv_norm = 1 / sqrt_(n2);
  const T w = q[0] * inv_norm, x = q[1] * inv_norm, y = q[2] * inv_norm, z = q[3] * inv_norm;
  Rq[0] = 1 - 2 * (y * y + z * z);
  Rq[1] = 2 * (x * y - w * z);
  Rq[2] = 2 * (x * z + w * y);
  Rq[3] = 2 * (x * y + w * z);
  Rq[4] = 1 - 2 * (x * x + z * z);
  Rq[5] = 2 * (y * z - w * x);
  Rq[6] = 2 * (x * z - w * y);
  Rq[7] = 2 * (y * z + w * x);
  Rq[8] = 1 - 2 * (x * x + y * y);
}

// SH basis (degree <= 3) at unit direction d, and optionally its gradient w.r.t. d ([16][3]).
template <typename T>
inline void sh_basis(int degree, const T* d, T* b, T* db) {
  using S = typename Num<T>::S;
  const T x = d[0], y = d[1], z = d[2];
  b[0] = splat<T>(S(SH_C0));
  if (db) std::fill(db, db + 48, splat<T>(S(0)));
  if (degree < 1) return;
  const S c1 = S(SH_C1);
  b[1] = -c1 * y;
  b[2] = c1 * z;
  b[3] = -c1 * x;
  if (db) {
    db[1 * 3 + 1] = splat<T>(-c1);
    db[2 * 3 + 2] = splat<T>(c1);
    db[3 * 3 + 0] = splat<T>(-c1);
  }
  if (degree < 2) return;
  const T xx = x * x, yy = y * y, zz = z * z, xy = x * y, yz = y * z, xz = x * z;
  b[4] = S(SH_C2[0]) * xy;
  b[5] = S(SH_C2[1]) * yz;
  b[6] = S(SH_C2[2]) * (2 * zz - xx - yy);
  b[7] = S(SH_C2[3]) * xz;
  b[8] = S(SH_C2[4]) * (xx - yy);
  if (db) {
    db[4 * 3 + 0] = S(SH_C2[0]) * y, db[4 * 3 + 1] = S(SH_C2[0]) * x;
    db[5 * 3 + 1] = S(SH_C2[1]) * z, db[5 * 3 + 2] = S(SH_C2[1]) * y;
    db[6 * 3 + 0] = -2 * S(SH_C2[2]) * x, db[6 * 3 + 1] = -2 * S(SH_C2[2]) * y, db[6 * 3 + 2] = 4 * S(SH_C2[2]) * z;
    db[7 * 3 + 0] = S(SH_C2[3]) * z, db[7 * 3 + 2] = S(SH_C2[3]) * x;
    db[8 * 3 + 0] = 2 * S(SH_C2[4]) * x, db[8 * 3 + 1] = -2 * S(SH_C2[4]) * y;
  }
  if (degree < 3) return;
  b[9] = S(SH_C3[0]) * y * (3 * xx - yy);
  b[10] = S(SH_C3[1]) * xy * z;
  b[11] = S(SH_C3[2]) * y * (4 * zz - xx - yy);
  b[12] = S(SH_C3[3]) * z * (2 * zz - 3 * xx - 3 * yy);
  b[13] = S(SH_C3[4]) * x * (4 * zz - xx - yy);
  b[14] = S(SH_C3[5]) * z * (xx - yy);
  b[15] = S(SH_C3[6]) * x * (xx - 3 * yy);
  if (db) {
    db[9 * 3 + 0] = S(SH_C3[0]) * 6 * xy, db[9 * 3 + 1] = S(SH_C3[0]) * (3 * xx - 3 * yy);
    db[10 * 3 + 0] = S(SH_C3[1]) * yz, db[10 * 3 + 1] = S(SH_C3[1]) * xz, db[10 * 3 + 2] = S(SH_C3[1]) * xy;
    db[11 * 3 + 0] = -2 * S(SH_C3[2]) * xy, db[11 * 3 + 1] = S(SH_C3[2]) * (4 * zz - xx - 3 * yy),
                db[11 * 3 + 2] = 8 * S(SH_C3[2]) * yz;
    db[12 * 3 + 0] = -6 * S(SH_C3[3]) * xz, db[12 * 3 + 1] = -6 * S(SH_C3[3]) * yz,
                db[12 * 3 + 2] = S(SH_C3[3]) * (6 * zz - 3 * xx - 3 * yy);
    db[13 * 3 + 0] = S(SH_C3[4]) * (4 * zz - 3 * xx - yy), db[13 * 3 + 1] = -2 * S(SH_C3[4]) * xy,
                db[13 * 3 + 2] = 8 * S(SH_C3[4]) * xz;
    db[14 * 3 + 0] = 2 * S(SH_C3[5]) * xz, db[14 * 3 + 1] = -2 * S(SH_C3[5]) * yz,
                db[14 * 3 + 2] = S(SH_C3[5]) * (xx - yy);
    db[15 * 3 + 0] = S(SH_C3[6]) * (3 * xx - 3 * yy), db[15 * 3 + 1] = -6 * S(SH_C3[6]) * xy;
  }
}

// The inputs of one Gaussian (or of 16, one per lane).
template <typename T>
struct GaussIn {
  T m[3], q[4], s[3], op;
  T co[48];  // SH coefficients [(degree + 1)^2][3] (only those the degree uses)
};

template <typename T>
inline void gather_inputs(const Params<typename Num<T>::S>& P, int64_t i0, int n, GaussIn<T>& in) {
  for (int r = 0; r < 3; ++r) in.m[r] = gather<T>(P.means, i0, n, 3, r);
  for (int r = 0; r < 4; ++r) in.q[r] = gather<T>(P.quats, i0, n, 4, r);
  for (int r = 0; r < 3; ++r) in.s[r] = gather<T>(P.scales, i0, n, 3, r);
  in.op = gather<T>(P.opac, i0, n, 1, 0);
  if (P.sh_degree >= 0) {
    const int ncol = 3 * (P.sh_degree + 1) * (P.sh_degree + 1);
    const int64_t stride = static_cast<int64_t>(P.K) * 3;
    if constexpr (Num<T>::L == TILE) {
      if (n == TILE && stride % TILE == 0) {  // 16 rows of whole vectors: load them and transpose (no gathers)
        for (int c0 = 0; c0 < ncol; c0 += TILE) {
          T block[TILE];
          for (int l = 0; l < TILE; ++l) block[l] = load_vf(P.colors + (i0 + l) * stride + c0);
          transpose16(block);
          for (int c = 0; c < TILE && c0 + c < 48; ++c) in.co[c0 + c] = block[c];
        }
        return;
      }
    }
    for (int k = 0; k < ncol; ++k) in.co[k] = gather<T>(P.colors, i0, n, stride, k);
  }
}

// Problems with the input values that the forward reports (bits of its first result). rasterize.py turns them
// into errors, and computes the same bits with torch reductions for the other backends.
enum ValueProblem : int {
  NONFINITE_MEANS = 1 << 0,  // NaN or +-inf in means, quats, scales, opacities, colors, channels, background
  NONFINITE_QUATS = 1 << 1,
  NONFINITE_SCALES = 1 << 2,
  NONFINITE_OPACITIES = 1 << 3,
  NONFINITE_COLORS = 1 << 4,
  NONFINITE_CHANNELS = 1 << 5,
  NONFINITE_BACKGROUND = 1 << 6,
  NEGATIVE_SCALE = 1 << 7,
  OPACITY_OUT_OF_RANGE = 1 << 8,  // outside [0, 1]
  ZERO_QUATERNION = 1 << 9,
};

// False if p[0, n) holds a NaN or an infinity: a value is finite iff its bits without the sign are below those of
// +inf. An integer max reduction, which the compiler vectorises (a float sum would run one add at a time).
template <typename S>
inline bool all_finite(const S* p, int64_t n) {
  using U = std::conditional_t<sizeof(S) == 4, uint32_t, uint64_t>;
  const S inf = std::numeric_limits<S>::infinity();
  U inf_bits, largest = 0;
  std::memcpy(&inf_bits, &inf, sizeof(U));
  for (int64_t i = 0; i < n; ++i) {
    U u;
    std::memcpy(&u, p + i, sizeof(U));
    largest = std::max<U>(largest, u & (~U(0) >> 1));  // without the sign bit
  }
  return largest < inf_bits;
}

// The ValueProblem bits of Gaussians [i0, i1). Run on each chunk just before it is projected, so the chunk's
// inputs are read from memory once.
template <typename S>
int value_problems(const Params<S>& P, int64_t i0, int64_t i1) {
  const int64_t n = i1 - i0, kc = P.sh_degree >= 0 ? 3 * static_cast<int64_t>(P.K) : 3;
  int bits = 0;
  if (!all_finite(P.means + 3 * i0, 3 * n)) bits |= NONFINITE_MEANS;
  if (!all_finite(P.quats + 4 * i0, 4 * n)) bits |= NONFINITE_QUATS;
  if (!all_finite(P.scales + 3 * i0, 3 * n)) bits |= NONFINITE_SCALES;
  if (!all_finite(P.opac + i0, n)) bits |= NONFINITE_OPACITIES;
  if (!all_finite(P.colors + kc * i0, kc * n)) bits |= NONFINITE_COLORS;
  if (!all_finite(P.channels + P.C * i0, P.C * n)) bits |= NONFINITE_CHANNELS;
  bool negative = false, outside = false, zero_q = false;
  for (int64_t i = 3 * i0; i < 3 * i1; ++i) negative |= P.scales[i] < S(0);
  for (int64_t i = i0; i < i1; ++i) outside |= !(P.opac[i] >= S(0) && P.opac[i] <= S(1));
  for (int64_t i = i0; i < i1; ++i) {
    const S* q = P.quats + 4 * i;
    zero_q |= q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3] == S(0);
  }
  return bits | (negative ? NEGATIVE_SCALE : 0) | (outside ? OPACITY_OUT_OF_RANGE : 0) | (zero_q ? ZERO_QUATERNION : 0);
}

// Everything the projection computes for one Gaussian (or 16); the backward recomputes it instead of storing it.
template <typename T>
struct ProjOne {
  using M = MaskT<T>;
  M live;  // in front of the camera (near < z < far), non-degenerate 2D covariance, 3-sigma square on screen
  T radius;
  T mc[3], Rq[9], inv_qnorm, M_[9], cov_c[9], J[6], tx, ty, a, b, c, det;
  M clip_x, clip_y;
  T mean2d[2], conic[3];
  M axis[3];  // one-hot: the shortest scale axis (the first on ties, like torch.argmin)
  T flip, normal[3], nm;  // nm = n . mean_c after the flip (<= 0); plane distance = |nm|
  T dir[3], dnorm, basis[16], raw[3];
};

template <typename T>
inline void project_one(const Params<typename Num<T>::S>& P, const Camera<typename Num<T>::S>& cam,
                        const GaussIn<T>& in, ProjOne<T>& o) {
  using S = typename Num<T>::S;
  using M = MaskT<T>;
  const S* R = cam.R;
  const T* m = in.m;
  for (int r = 0; r < 3; ++r) o.mc[r] = R[3 * r] * m[0] + R[3 * r + 1] * m[1] + R[3 * r + 2] * m[2] + cam.t[r];
  const T x = o.mc[0], y = o.mc[1], z = o.mc[2];
  const M in_depth = gt(z, cam.near) & lt(z, cam.far);

  quat_to_rot(in.q, o.Rq, o.inv_qnorm);
  const T* s = in.s;
  // M = R_view @ Rq @ diag(s)
  for (int r = 0; r < 3; ++r)
    for (int col = 0; col < 3; ++col)
      o.M_[3 * r + col] =
          (R[3 * r] * o.Rq[col] + R[3 * r + 1] * o.Rq[3 + col] + R[3 * r + 2] * o.Rq[6 + col]) * s[col];
  for (int r = 0; r < 3; ++r)
    for (int col = 0; col < 3; ++col)
      o.cov_c[3 * r + col] = o.M_[3 * r] * o.M_[3 * col] + o.M_[3 * r + 1] * o.M_[3 * col + 1] +
                             o.M_[3 * r + 2] * o.M_[3 * col + 2];

  const T rz = 1 / z;
  const T ux = x / z, uy = y / z;
  o.clip_x = not_(ge(ux, -cam.lim_x_neg) & le(ux, cam.lim_x_pos));
  o.clip_y = not_(ge(uy, -cam.lim_y_neg) & le(uy, cam.lim_y_pos));
  o.tx = z * min_(splat<T>(cam.lim_x_pos), max_(splat<T>(-cam.lim_x_neg), ux));
  o.ty = z * min_(splat<T>(cam.lim_y_pos), max_(splat<T>(-cam.lim_y_neg), uy));
  const T zero = splat<T>(S(0));
  o.J[0] = cam.fx * rz, o.J[1] = zero, o.J[2] = -cam.fx * o.tx * rz * rz;
  o.J[3] = zero, o.J[4] = cam.fy * rz, o.J[5] = -cam.fy * o.ty * rz * rz;
  // cov2d = J cov_c J^T (J is 2x3)
  T JC[6];
  for (int r = 0; r < 2; ++r)
    for (int col = 0; col < 3; ++col)
      JC[3 * r + col] = o.J[3 * r] * o.cov_c[col] + o.J[3 * r + 1] * o.cov_c[3 + col] + o.J[3 * r + 2] * o.cov_c[6 + col];
  o.a = JC[0] * o.J[0] + JC[1] * o.J[1] + JC[2] * o.J[2] + S(DILATION);
  o.b = JC[0] * o.J[3] + JC[1] * o.J[4] + JC[2] * o.J[5];
  o.c = JC[3] * o.J[3] + JC[4] * o.J[4] + JC[5] * o.J[5] + S(DILATION);
  o.det = o.a * o.c - o.b * o.b;
  const M positive = gt(o.det, S(0));
  o.conic[0] = o.c / o.det, o.conic[1] = -o.b / o.det, o.conic[2] = o.a / o.det;
  o.mean2d[0] = cam.fx * x / z + cam.cx;
  o.mean2d[1] = cam.fy * y / z + cam.cy;

  const T mid = S(0.5) * (o.a + o.c);
  const T lam = mid + sqrt_(max_(mid * mid - o.det, splat<T>(S(0.1))));
  o.radius = ceil_(S(3) * sqrt_(lam));
  const T u = o.mean2d[0], v = o.mean2d[1];
  const M on_screen =
      gt(u + o.radius, S(0)) & lt(u - o.radius, S(cam.W)) & gt(v + o.radius, S(0)) & lt(v - o.radius, S(cam.H));
  o.live = in_depth & positive & on_screen;

  const M first_shorter = lt(s[1], s[0]);
  const M third = lt(s[2], sel(first_shorter, s[1], s[0]));
  o.axis[2] = third;
  o.axis[1] = first_shorter & not_(third);
  o.axis[0] = not_(first_shorter) & not_(third);
  T n[3];
  for (int r = 0; r < 3; ++r) {
    T col[3];  // column `axis` of Rq
    for (int k = 0; k < 3; ++k) col[k] = sel(o.axis[1], o.Rq[3 * k + 1], sel(o.axis[2], o.Rq[3 * k + 2], o.Rq[3 * k]));
    n[r] = R[3 * r] * col[0] + R[3 * r + 1] * col[1] + R[3 * r + 2] * col[2];
  }
  o.flip = sel(gt(n[0] * o.mc[0] + n[1] * o.mc[1] + n[2] * o.mc[2], S(0)), splat<T>(S(-1)), splat<T>(S(1)));
  for (int r = 0; r < 3; ++r) o.normal[r] = n[r] * o.flip;
  o.nm = o.normal[0] * o.mc[0] + o.normal[1] * o.mc[1] + o.normal[2] * o.mc[2];

  if (P.sh_degree >= 0) {
    T d[3];
    for (int r = 0; r < 3; ++r) d[r] = m[r] - cam.campos[r];
    o.dnorm = max_(sqrt_(d[0] * d[0] + d[1] * d[1] + d[2] * d[2]), splat<T>(S(1e-12)));
    for (int r = 0; r < 3; ++r) o.dir[r] = d[r] / o.dnorm;
    sh_basis(P.sh_degree, o.dir, o.basis, static_cast<T*>(nullptr));
    const int nb = (P.sh_degree + 1) * (P.sh_degree + 1);
    for (int ch = 0; ch < 3; ++ch) {
      T acc = zero;
      for (int k = 0; k < nb; ++k) acc += o.basis[k] * in.co[3 * k + ch];
      o.raw[ch] = acc + S(0.5);
    }
  }
}

template <typename S>
struct Workspace {
  // Sort and bin.
  std::vector<uint64_t> items, items_tmp;  // sort: camera z's bits << 32 | index
  std::vector<int32_t> live_ids;
  std::vector<int32_t> rect;  // [N, 4] tile rectangle x0, y0, x1, y1
  std::vector<int32_t> rect_sorted;  // [live, 4] the same, in depth order
  std::vector<int32_t> run_counts;  // [run][tile] binning: pairs of a run of depth-sorted Gaussians per tile
  std::vector<S> depth;
  std::vector<S> grads;  // per-thread backward gradient buffers [thread][N][G], valid where `seen`
  std::vector<uint8_t> seen;  // [thread][N]: this thread wrote Gaussian i's gradient row in this call
};

template <typename S>
Workspace<S>& workspace() {
  static Workspace<S> ws;
  return ws;
}

// Sorts items by their high 32 bits, stably (LSD radix, 8-bit digits): the histograms of all four digits from one
// read, and a digit that all items share is skipped. Items of 8 bytes move in one store, not a key's and a value's.
void radix_sort(std::vector<uint64_t>& items, std::vector<uint64_t>& tmp) {
  const size_t n = items.size();
  tmp.resize(n);
  uint32_t count[4][257] = {};
  for (size_t i = 0; i < n; ++i) {
    const uint32_t key = static_cast<uint32_t>(items[i] >> 32);
    for (int d = 0; d < 4; ++d) ++count[d][((key >> (8 * d)) & 255u) + 1];
  }
  for (int d = 0; d < 4; ++d) {
    uint32_t* c = count[d];
    if (std::find(c + 1, c + 257, static_cast<uint32_t>(n)) != c + 257) continue;  // one bucket holds them all
    for (int b = 0; b < 256; ++b) c[b + 1] += c[b];
    const int shift = 32 + 8 * d;
    for (size_t i = 0; i < n; ++i) tmp[c[(items[i] >> shift) & 255u]++] = items[i];
    items.swap(tmp);
  }
}

template <typename S>
inline int floor_div_clamped(S v, int lo, int hi) {
  // floor(v / TILE) clamped to [lo, hi], safe for huge or tiny v
  const S f = std::floor(v / S(TILE));
  if (!(f > S(lo))) return lo;
  if (!(f < S(hi))) return hi;
  return static_cast<int>(f);
}

// One 4x4 block (a VF or VM of 4-byte or 8-byte lanes) into a [.., W] array of E from its top-left pixel (the
// forward's OutputBand, whole blocks). 4-byte lanes go through 128-bit pieces of the registers where AVX has
// them: reading lanes back from a vector just stored to memory stalls on every read.
template <typename E, typename Vec>
inline void store_block(E* dst, int64_t W, const Vec& v) {
#if defined(__AVX512F__)
  if constexpr (sizeof(Vec) == 64 && !is_split<Vec> && sizeof(E) == 4 && sizeof(v[0]) == 4) {
    const __m512i x = reinterpret_cast<__m512i>(v);
    _mm_storeu_si128(reinterpret_cast<__m128i*>(dst), _mm512_castsi512_si128(x));
    _mm_storeu_si128(reinterpret_cast<__m128i*>(dst + W), _mm512_extracti32x4_epi32(x, 1));
    _mm_storeu_si128(reinterpret_cast<__m128i*>(dst + 2 * W), _mm512_extracti32x4_epi32(x, 2));
    _mm_storeu_si128(reinterpret_cast<__m128i*>(dst + 3 * W), _mm512_extracti32x4_epi32(x, 3));
    return;
  }
#elif defined(__AVX2__)
  if constexpr (is_split<Vec> && SplitInfo<Vec>::K == 2 && sizeof(reg(v, 0)) == 32 && sizeof(E) == 4 &&
                sizeof(v[0]) == 4) {
    for (int k = 0; k < 2; ++k) {
      const __m256i x = reinterpret_cast<__m256i>(reg(v, k));
      _mm_storeu_si128(reinterpret_cast<__m128i*>(dst + 2 * k * W), _mm256_castsi256_si128(x));
      _mm_storeu_si128(reinterpret_cast<__m128i*>(dst + (2 * k + 1) * W), _mm256_extracti128_si256(x, 1));
    }
    return;
  }
#endif
  for (int r = 0; r < BLOCK; ++r)
    for (int c = 0; c < BLOCK; ++c) dst[r * W + c] = static_cast<E>(v[BLOCK * r + c]);
}

// One 4x4 block from an image with row stride W, from its top-left pixel: its first w columns of its first h rows
// (fewer at the image's edges); other lanes are kept.
template <typename S>
inline void load_block(VF<S>& v, const S* src, int64_t W, int w, int h) {
  S* lanes = reinterpret_cast<S*>(&v);  // (a memcpy of a constant size is inlined, one of a variable size is a call)
  for (int r = 0; r < h; ++r) {
    if (w == BLOCK)
      std::memcpy(lanes + BLOCK * r, src + r * W, sizeof(S) * BLOCK);
    else
      for (int c = 0; c < w; ++c) lanes[BLOCK * r + c] = src[r * W + c];
  }
}

// An upstream gradient image [channels, H, W] or [H, W] with whatever strides autograd gives it (the planar
// view of an [H, W, C] gradient has column stride C), or undefined: zero.
template <typename S>
struct GradImage {
  const S* p = nullptr;
  int64_t sc = 0, sy = 0, sx = 0;  // element strides of channel, row and column
  explicit GradImage(const torch::Tensor& t) {
    if (!t.defined()) return;
    p = t.data_ptr<S>();
    const int64_t d = t.dim();
    sx = t.stride(d - 1), sy = t.stride(d - 2), sc = d == 3 ? t.stride(0) : 0;
  }
  explicit operator bool() const { return p != nullptr; }
  // Channel ch of the 4x4 block with top-left pixel (x, y), its first w columns of its first h rows; other lanes
  // are kept.
  void load(VF<S>& v, int ch, int x, int y, int w, int h) const {
    const S* q = p + ch * sc + y * sy + x * sx;
    if (sx == 1) return load_block(v, q, sy, w, h);
    for (int r = 0; r < h; ++r)
      for (int c = 0; c < w; ++c) v[BLOCK * r + c] = q[r * sy + c * sx];
  }
};

// Makes v at least n long. Per-tile buffers only grow: resizing down and up again would zero-fill them per tile.
template <typename Vec>
inline void grow(Vec& v, size_t n) {
  if (v.size() < n) v.resize(n);
}

// A Gaussian as one tile's compositing reads it, in a contiguous per-tile array.
template <typename S>
struct TileGaussian {
  S mx, my, op;
  Quadratic<S> q;
  int32_t id;
};

// Per-block lists of one tile: for each of its 16 blocks, the positions (in the tile's depth-ordered list) of the
// Gaussians whose alpha >= 1/255 ellipse meets a pixel centre of the block, in depth order; and the Gaussians'
// records in list order.
template <typename S>
class BlockLists {
 public:
  // Also prefetches each Gaussian's feature record (F values), which the tile reads after the lists are built:
  // the records are scattered over memory, and waiting for them was a fifth of the forward's time.
  // hits[k]: the blocks_hit bits of the tile's k-th Gaussian, kept for the backward.
  void build(const S* geom, const S* feats, int F, const int32_t* ids, int count, const TileFrame<S>& tf,
             int16_t* hits) {
    stride_ = count + TILE;  // room for a whole-vector store past a full list's end
    grow(pos_, static_cast<size_t>(TILE) * stride_);
    grow(gauss_, static_cast<size_t>(std::max(count, 1)));
    const int64_t feat_bytes = static_cast<int64_t>(F) * sizeof(S);
    for (int k = 0; k < count; ++k) {
      if (k + 8 < count) {
        __builtin_prefetch(geom + GEOM * static_cast<int64_t>(ids[k + 8]));
        const char* f = reinterpret_cast<const char*>(feats + static_cast<int64_t>(F) * ids[k + 8]);
        for (int64_t b = 0; b < feat_bytes; b += 64) __builtin_prefetch(f + b);
        __builtin_prefetch(f + feat_bytes - 1);
      }
      const S* g = geom + GEOM * static_cast<int64_t>(ids[k]);
      gauss_[k] = {g[0], g[1], g[5], Quadratic<S>::of_conic(g[2], g[3], g[4]), ids[k]};
      hits[k] = static_cast<int16_t>(blocks_hit(g, tf));
    }
    std::fill(size_, size_ + TILE, 0);
    int k = 0;
#if defined(__AVX512F__) && defined(__AVX512BW__) && defined(__AVX512VL__)
    // 16 Gaussians at a time: per block, the positions whose bit is set, packed by one compress and stored as a
    // whole vector (its lanes past the list's end are overwritten by the next entries, or never read).
    const __m512i lanes = _mm512_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15);
    for (; k < count; k += TILE) {
      const __mmask16 valid = count - k >= TILE ? 0xFFFF : static_cast<__mmask16>((1u << (count - k)) - 1);
      const __m512i h = _mm512_cvtepu16_epi32(_mm256_maskz_loadu_epi16(valid, hits + k));
      const __m512i positions = _mm512_add_epi32(lanes, _mm512_set1_epi32(k));
      for (int b = 0; b < TILE; ++b) {
        const __mmask16 in_block = _mm512_test_epi32_mask(h, _mm512_set1_epi32(1 << b));
        _mm512_storeu_si512(pos_.data() + static_cast<size_t>(b) * stride_ + size_[b],
                            _mm512_maskz_compress_epi32(in_block, positions));
        size_[b] += __builtin_popcount(in_block);
      }
    }
#endif
    for (; k < count; ++k) {
      const uint32_t bits = static_cast<uint16_t>(hits[k]);
      // Written to every block, kept only where it hits: no branch to mispredict.
      for (int b = 0; b < TILE; ++b) {
        pos_[static_cast<size_t>(b) * stride_ + size_[b]] = k;
        size_[b] += (bits >> b) & 1;
      }
    }
  }
  const int32_t* block(int b) const { return pos_.data() + static_cast<size_t>(b) * stride_; }
  int size(int b) const { return size_[b]; }
  const TileGaussian<S>& gaussian(int k) const { return gauss_[k]; }

 private:
  std::vector<int32_t> pos_;  // [TILE][stride_]
  std::vector<TileGaussian<S>> gauss_;  // [count]
  int size_[TILE] = {};
  int stride_ = 0;
};

// out[c0 + c] = sum_j w[j] * x(j)[c0 + c] for NC channels, the sums held in registers. x(j)[c] is a scalar
// (broadcast: a Gaussian's feature) or a VF (a block of an image).
template <typename S, int NC, typename X>
inline void weighted_sum_chunk(const VF<S>* w, int n, const X& x, int c0, VF<S>* out) {
  VF<S> acc[NC];
  for (int c = 0; c < NC; ++c) acc[c] = VF<S>{} + S(0);
  for (int j = 0; j < n; ++j) {
    const auto xj = x(j);
    const VF<S> wj = w[j];
    for (int c = 0; c < NC; ++c) acc[c] += wj * xj[c0 + c];
  }
  for (int c = 0; c < NC; ++c) out[c0 + c] = acc[c];
}

// At most this many channels per chunk: their sums, the weight and one operand fit the vector registers (32 on
// AVX-512 and NEON, 16 on AVX2 and SSE2; 16 channels measured best on AVX-512).
#if defined(__AVX512F__)
constexpr int SUM_CHUNK = 16;
#elif defined(__aarch64__)
constexpr int SUM_CHUNK = (32 - 3) / Lanes<float>::K;
#else
constexpr int SUM_CHUNK = (16 - 3) / Lanes<float>::K;
#endif

template <typename S, typename X, int NC = SUM_CHUNK>
inline void weighted_sum_dispatch(int nc, const VF<S>* w, int n, const X& x, int c0, VF<S>* out) {
  if constexpr (NC > 0) {
    if (nc == NC) return weighted_sum_chunk<S, NC>(w, n, x, c0, out);
    return weighted_sum_dispatch<S, X, NC - 1>(nc, w, n, x, c0, out);
  }
}

// The first channel of chunk k when F channels are cut into `chunks` chunks as even as possible.
constexpr int chunk_begin(int F, int chunks, int k) {
  int c0 = 0;
  for (int i = 0; i < k; ++i) c0 += (F - c0 + (chunks - i) - 1) / (chunks - i);
  return c0;
}

template <typename S, int NF, int K, typename X>
inline void weighted_sums_fixed(const VF<S>* w, int n, const X& x, VF<S>* out) {
  constexpr int chunks = (NF + SUM_CHUNK - 1) / SUM_CHUNK;
  if constexpr (K < chunks) {
    constexpr int c0 = chunk_begin(NF, chunks, K), nc = chunk_begin(NF, chunks, K + 1) - c0;
    weighted_sum_chunk<S, nc>(w, n, x, c0, out);
    weighted_sums_fixed<S, NF, K + 1>(w, n, x, out);
  }
}

// out[c] = sum_j w[j] * x(j)[c] for all F channels, in as few register-sized chunks as possible. NF > 0: F = NF
// known at compile time, so every channel's offset is a constant; with offsets known only at run time the loops ran
// out of registers and reloaded them from the stack.
template <int NF, typename S, typename X>
inline void weighted_sums(const VF<S>* w, int n, int F, const X& x, VF<S>* out) {
  if constexpr (NF > 0) {
    weighted_sums_fixed<S, NF, 0>(w, n, x, out);
  } else {
    const int chunks = (F + SUM_CHUNK - 1) / SUM_CHUNK;
    for (int k = 0; k < chunks; ++k) {
      const int c0 = chunk_begin(F, chunks, k);
      weighted_sum_dispatch<S>(chunk_begin(F, chunks, k + 1) - c0, w, n, x, c0, out);
    }
  }
}

// fn(std::integral_constant<int, NF>{}): NF = F for the feature counts of the training stages (3 + C + 5: C = 0 in
// stage 1, 9 language latents in stage 2, 12 with instance features in stage 3), so that their loops over the
// features are unrolled with constant offsets; NF = 0 (F at run time) otherwise.
template <typename Fn>
inline auto with_feature_count(int F, Fn&& fn) {
  switch (F) {
    case 8: return fn(std::integral_constant<int, 8>{});
    case 17: return fn(std::integral_constant<int, 17>{});
    case 20: return fn(std::integral_constant<int, 20>{});
    default: return fn(std::integral_constant<int, 0>{});
  }
}

// Channel c of one block of a planar [F][TILE] array of a tile's blocks.
template <typename S>
struct PlanarBlock {
  const VF<S>* p;
  const VF<S>& operator[](int c) const { return p[c * TILE]; }
};

// The forward's outputs for a run of consecutive tiles of one tile row, [planes][TILE rows][pitch] and the last
// contributors [TILE rows][pitch], copied out to the images when the run ends: each plane's rows then go out one
// after another, a sequential stream that the hardware prefetcher follows. Copied out tile by tile, the 22 planes'
// 16 rows were hundreds of short streams, each cache line waiting for its read-for-ownership: that was 13% of the
// forward (measured by leaving the copy out).
template <typename S>
class OutputBand {
 public:
  // pitch: the image width rounded up to whole tiles (whole 4x4 blocks are stored).
  OutputBand(const std::vector<S*>& images, int32_t* last, int W, int H, int pitch)
      : images_(images), last_(last), W_(W), H_(H), pitch_(pitch),
        band_(images.size() * TILE * static_cast<size_t>(pitch)), band_last_(TILE * static_cast<size_t>(pitch)) {}
  // Makes tile (tx, ty) part of the run, copying out the run first if the tile does not extend it.
  void add_tile(int tx, int ty) {
    if (ty != ty_ || (tx != x1_ && tx != x0_ - 1)) {
      flush();
      ty_ = ty, x0_ = x1_ = tx;
    }
    x0_ = std::min(x0_, tx), x1_ = std::max(x1_, tx + 1);
  }
  // Row 0 of plane q (or of the last contributors) of the band; tile tx starts TILE * tx further.
  S* plane(int q) { return band_.data() + q * TILE * static_cast<size_t>(pitch_); }
  int32_t* last() { return band_last_.data(); }
  int pitch() const { return pitch_; }
  void flush() {
    if (ty_ < 0 || x1_ <= x0_) return;
    const int c0 = TILE * x0_, width = std::min(TILE * x1_, W_) - c0, rows = std::min(TILE, H_ - TILE * ty_);
    const int64_t row0 = static_cast<int64_t>(TILE) * ty_;
    for (size_t q = 0; q < images_.size(); ++q)
      for (int r = 0; r < rows; ++r)
        std::memcpy(images_[q] + (row0 + r) * W_ + c0, plane(static_cast<int>(q)) + r * pitch_ + c0, sizeof(S) * width);
    for (int r = 0; r < rows; ++r)
      std::memcpy(last_ + (row0 + r) * W_ + c0, band_last_.data() + r * pitch_ + c0, sizeof(int32_t) * width);
    ty_ = -1;
  }

 private:
  const std::vector<S*>& images_;
  int32_t* last_;
  const int W_, H_, pitch_;
  std::vector<S> band_;
  std::vector<int32_t> band_last_;
  int ty_ = -1, x0_ = 0, x1_ = 0;  // the run: tiles x0_ .. x1_ - 1 of tile row ty_
};

// Returns the ValueProblem bits and, when there are none, the images and the state the backward needs.
template <typename S>
std::pair<int64_t, std::vector<torch::Tensor>> forward_impl(const Params<S>& P, const Camera<S>& cam,
                                                            torch::TensorOptions fopt, torch::Tensor means2d_t) {
  Timer timer;
  auto& ws = workspace<S>();
  const int64_t N = P.N;
  const int F = P.F, C = P.C, W = cam.W, H = cam.H;
  const int ntiles = cam.tiles_x * cam.tiles_y;
  const int nthreads = at::get_num_threads();
  auto iopt = torch::TensorOptions().dtype(torch::kInt32);

  auto geom_t = torch::empty({N, GEOM}, fopt);
  auto feats_t = torch::empty({N, F}, fopt);
  if (!means2d_t.defined()) means2d_t = torch::empty({N, 2}, fopt);
  auto radii_t = torch::empty({N}, iopt);
  S* geom = geom_t.data_ptr<S>();
  S* feats = feats_t.data_ptr<S>();
  S* means2d = means2d_t.data_ptr<S>();
  int32_t* radii = radii_t.data_ptr<int32_t>();
  ws.rect.resize(4 * N);
  ws.depth.resize(N);
  std::vector<uint8_t> live(N);

  // Projection: 16 Gaussians per step in float (one per lane), one at a time in double.
  using T = std::conditional_t<std::is_same_v<S, float>, VF<float>, S>;
  constexpr int L = Num<T>::L;
  std::atomic<int> problems{all_finite(P.background, 3) ? 0 : NONFINITE_BACKGROUND};
  parallel_chunks(nthreads, N, 1024, [&](int64_t c0, int64_t c1) {
    if (const int bits = value_problems(P, c0, c1)) problems.fetch_or(bits, std::memory_order_relaxed);
    for (int64_t i0 = c0; i0 < c1; i0 += L) {
      const int n = static_cast<int>(std::min<int64_t>(L, c1 - i0));
      GaussIn<T> in;
      gather_inputs(P, i0, n, in);
      ProjOne<T> o;
      project_one(P, cam, in, o);
      // alpha >= 1/255 inside the ellipse d^T conic d <= k, k = 2 log(255 opacity); its half-extents (+ margin)
      const T k = S(2) * log_(max_(in.op * S(255), splat<T>(S(1))));
      const T ex = sqrt_(k * o.a) * S(1.001) + S(0.01), ey = sqrt_(k * o.c) * S(1.001) + S(0.01);
      bool live_lane[L];
      mask_lanes(o.live, live_lane);
      for (int l = 0; l < n; ++l) {
        const int64_t i = i0 + l;
        const bool visible = live_lane[l];
        const S mx = lane(o.mean2d[0], l), my = lane(o.mean2d[1], l);
        radii[i] = visible ? static_cast<int32_t>(lane(o.radius, l)) : 0;
        means2d[2 * i] = visible ? mx : S(0);
        means2d[2 * i + 1] = visible ? my : S(0);
        const S op = P.opac[i];
        live[i] = 0;
        if (!visible || !(op >= S(ALPHA_MIN))) continue;
        S* g = geom + GEOM * i;
        const S exl = lane(ex, l), eyl = lane(ey, l);
        g[0] = mx, g[1] = my, g[2] = lane(o.conic[0], l), g[3] = lane(o.conic[1], l), g[4] = lane(o.conic[2], l);
        g[5] = op, g[6] = eyl, g[7] = lane(k, l) * lane(o.c, l);
        // Tile rectangle of the ellipse's box, with a small margin for rounding.
        int32_t* rc = ws.rect.data() + 4 * i;
        rc[0] = floor_div_clamped(mx - exl - S(0.5), 0, cam.tiles_x);
        rc[1] = floor_div_clamped(my - eyl - S(0.5), 0, cam.tiles_y);
        rc[2] = floor_div_clamped(mx + exl - S(0.5), -1, cam.tiles_x - 1) + 1;
        rc[3] = floor_div_clamped(my + eyl - S(0.5), -1, cam.tiles_y - 1) + 1;
        if (rc[0] >= rc[2] || rc[1] >= rc[3]) continue;
        live[i] = 1;
        ws.depth[i] = lane(o.mc[2], l);
        S* f = feats + static_cast<int64_t>(F) * i;
        if (P.sh_degree >= 0) {
          for (int ch = 0; ch < 3; ++ch) f[ch] = std::max(lane(o.raw[ch], l), S(0));
        } else {
          for (int ch = 0; ch < 3; ++ch) f[ch] = P.colors[3 * i + ch];
        }
        for (int ch = 0; ch < C; ++ch) f[3 + ch] = P.channels[static_cast<int64_t>(C) * i + ch];
        f[3 + C] = lane(o.mc[2], l);
        for (int r = 0; r < 3; ++r) f[4 + C + r] = lane(o.normal[r], l);
        f[7 + C] = std::abs(lane(o.nm, l));
      }
    }
  });
  timer.lap("project");
  if (problems.load()) return {problems.load(), {}};

  // Depth order of the live Gaussians, ties by index.
  auto& ids = ws.live_ids;
  ids.clear();
  if constexpr (std::is_same_v<S, float>) {
    ws.items.clear();
    for (int64_t i = 0; i < N; ++i) {
      if (!live[i]) continue;
      uint32_t key;
      std::memcpy(&key, &ws.depth[i], 4);  // z > 0: its bits sort as an unsigned integer
      ws.items.push_back(static_cast<uint64_t>(key) << 32 | static_cast<uint64_t>(i));
    }
    radix_sort(ws.items, ws.items_tmp);
    ids.resize(ws.items.size());
    for (size_t j = 0; j < ids.size(); ++j) ids[j] = static_cast<int32_t>(ws.items[j]);
  } else {
    for (int64_t i = 0; i < N; ++i)
      if (live[i]) ids.push_back(static_cast<int32_t>(i));
    std::stable_sort(ids.begin(), ids.end(), [&](int32_t p, int32_t q) { return ws.depth[p] < ws.depth[q]; });
  }
  timer.lap("sort");

  // Per-tile lists in depth order. The depth-sorted Gaussians are cut into runs; each run counts its pairs per
  // tile, then writes them from its own cursor: a tile's runs follow each other in depth order, whichever thread
  // takes which run.
  const int nlive = static_cast<int>(ids.size());
  ws.rect_sorted.resize(4 * static_cast<size_t>(nlive));
  for (int j = 0; j < nlive; ++j) std::memcpy(&ws.rect_sorted[4 * j], &ws.rect[4 * static_cast<size_t>(ids[j])], 16);
  const int32_t* rect = ws.rect_sorted.data();
  const int runs = std::max(1, std::min(4 * nthreads, nlive / 2048));
  ws.run_counts.assign(static_cast<size_t>(runs) * ntiles, 0);  // [run][tile]: pairs, then the run's cursor
  auto run_range = [&](int64_t run, int& j0, int& j1) {
    j0 = static_cast<int>(run * nlive / runs), j1 = static_cast<int>((run + 1) * nlive / runs);
  };
  parallel_items(nthreads, runs, [&](int, int64_t run) {
    int32_t* count = ws.run_counts.data() + run * ntiles;
    int j0, j1;
    run_range(run, j0, j1);
    for (int j = j0; j < j1; ++j) {
      const int32_t* rc = rect + 4 * j;
      for (int ty = rc[1]; ty < rc[3]; ++ty)
        for (int tx = rc[0]; tx < rc[2]; ++tx) ++count[ty * cam.tiles_x + tx];
    }
  });
  auto offsets_t = torch::empty({ntiles + 1}, iopt);
  int32_t* offsets = offsets_t.data_ptr<int32_t>();
  int32_t total = 0;
  for (int tIdx = 0; tIdx < ntiles; ++tIdx) {
    offsets[tIdx] = total;
    for (int run = 0; run < runs; ++run) {
      int32_t& c = ws.run_counts[static_cast<size_t>(run) * ntiles + tIdx];
      const int32_t n = c;
      c = total;  // now the run's first slot in this tile's list
      total += n;
    }
  }
  offsets[ntiles] = total;
  auto tile_ids_t = torch::empty({total}, iopt);
  auto tile_hits_t = torch::empty({total}, torch::TensorOptions().dtype(torch::kInt16));
  int32_t* tile_ids = tile_ids_t.data_ptr<int32_t>();
  int16_t* tile_hits = tile_hits_t.data_ptr<int16_t>();  // per pair: the blocks of the tile it meets (blocks_hit)
  parallel_items(nthreads, runs, [&](int, int64_t run) {
    int32_t* cursor = ws.run_counts.data() + run * ntiles;
    int j0, j1;
    run_range(run, j0, j1);
    for (int j = j0; j < j1; ++j) {
      const int32_t* rc = rect + 4 * j;
      for (int ty = rc[1]; ty < rc[3]; ++ty)
        for (int tx = rc[0]; tx < rc[2]; ++tx) tile_ids[cursor[ty * cam.tiles_x + tx]++] = ids[j];
    }
  });
  timer.lap("bin");

  // Images are planar ([channels, H, W]).
  const int64_t HW = static_cast<int64_t>(H) * W;
  auto color_t = torch::empty({3, H, W}, fopt);
  auto chan_t = torch::empty({C, H, W}, fopt);
  auto alpha_t = torch::empty({H, W}, fopt);
  auto depth_t = torch::empty({H, W}, fopt);
  auto normal_t = torch::empty({3, H, W}, fopt);
  auto plane_t = torch::empty({H, W}, fopt);
  auto tfinal_t = torch::empty({H, W}, fopt);
  auto last_t = torch::empty({H, W}, iopt);
  S *color = color_t.data_ptr<S>(), *chan = chan_t.data_ptr<S>(), *alpha = alpha_t.data_ptr<S>();
  S *depth = depth_t.data_ptr<S>(), *normal = normal_t.data_ptr<S>(), *plane = plane_t.data_ptr<S>();
  S* tfinal = tfinal_t.data_ptr<S>();
  int32_t* lastp = last_t.data_ptr<int32_t>();
  const S bg[3] = {P.background[0], P.background[1], P.background[2]};
  // The output planes in the order a tile buffers them: the F blended features (colour over the background), then
  // the final transmittance and alpha.
  std::vector<S*> planes;
  for (int ch = 0; ch < 3; ++ch) planes.push_back(color + ch * HW);
  for (int ch = 0; ch < C; ++ch) planes.push_back(chan + ch * HW);
  planes.push_back(depth);
  for (int r3 = 0; r3 < 3; ++r3) planes.push_back(normal + r3 * HW);
  planes.push_back(plane);
  planes.push_back(tfinal);
  planes.push_back(alpha);

  TwoEndedQueue tiles(ntiles);
  pool().run(nthreads, [&](int t) {
    using V = VF<S>;
    using Mk = VM<S>;
    // The outputs are written block by block into the band, then copied out. (Streaming stores past the caches
    // made the forward faster, but a training iteration 9% slower: the loss then reads the images from memory.
    // bench/stage1_ab.py measures that.)
    OutputBand<S> band(planes, lastp, W, H, TILE * cam.tiles_x);
    TileFrame<S> tf;
    BlockLists<S> blocks;
    std::vector<V> wbuf;  // [entries of one block] blending weight of each contributing Gaussian, per pixel
    std::vector<int32_t> wid;  // [entries of one block] its id
    std::vector<V> acc(F);  // [F] blended features of one block
    for (int64_t tIdx; tiles.next(t, tIdx);) {
      const int tx = tIdx % cam.tiles_x, ty = tIdx / cam.tiles_x;
      tf.set(tx * TILE, ty * TILE, std::min(TILE, W - tx * TILE), std::min(TILE, H - ty * TILE));
      band.add_tile(tx, ty);
      const int begin = offsets[tIdx], count = offsets[tIdx + 1] - begin;
      blocks.build(geom, feats, F, tile_ids + begin, count, tf, tile_hits + begin);
      grow(wbuf, count);
      grow(wid, count);
      for (int bk = 0; bk < TILE; ++bk) {
        const int bw = tf.bw[bk], bh = tf.bh[bk];
        if (bw == 0 || bh == 0) continue;
        const V px = tf.px[bk], py = tf.py[bk];
        V T_loop = V{} + S(1);
        Mk last_loop = Mk{} + 0;
        int n = 0;
        const int32_t* list = blocks.block(bk);
        const int m = blocks.size(bk);
        // P is the product of (1 - alpha) over the Gaussians so far, T the transmittance: a pixel composites
        // Gaussian j iff P after it is still >= T_MIN. P never grows (each factor is <= 1), so a pixel that stops
        // stays stopped, and the only chain from one Gaussian to the next is one multiply. Below T_MIN its value
        // no longer matters; the floor keeps it out of the denormals. Lanes outside the image start stopped.
        V P = sel(tf.inside[bk], V{} + S(1), V{});
        // In groups of 8 Gaussians: their alphas first (independent, no branches, so their exp2 chains overlap),
        // then the compositing.
        constexpr int GROUP = 8;
        for (int j0 = 0; j0 < m && any_lane(ge(P, S(T_MIN))); j0 += GROUP) {  // else every pixel is done
          const int jn = std::min(GROUP, m - j0);
          V alpha[GROUP];
          Mk counts[GROUP];
          for (int j = 0; j < jn; ++j) {
            const TileGaussian<S>& e = blocks.gaussian(list[j0 + j]);
            const V t = e.q.eval(px - e.mx, py - e.my);
            alpha[j] = vmin(e.op * vexp2(vmax(t, S(EXP2_FLOOR))), S(ALPHA_MAX));
            counts[j] = le(t, S(0)) & ge(alpha[j], S(ALPHA_MIN));
          }
          for (int j = 0; j < jn; ++j) {
            const int k = list[j0 + j];
            const V a = alpha[j];
            const V Pn = sel(counts[j], P * (S(1) - a), P);
            const Mk ok = counts[j] & ge(Pn, S(T_MIN));
            wbuf[n] = sel(ok, a * P, V{});
            wid[n] = blocks.gaussian(k).id;
            n += any_lane(ok);
            T_loop = sel(ok, Pn, T_loop);
            last_loop = sel(ok, Mk{} + (k + 1), last_loop);
            P = vmax(Pn, S(P_FLOOR));
          }
        }
        const auto features_of = [&](int j) { return feats + static_cast<int64_t>(F) * wid[j]; };
        with_feature_count(F, [&](auto nf) { weighted_sums<nf(), S>(wbuf.data(), n, F, features_of, acc.data()); });
        // The block's place in the band.
        const int pitch = band.pitch(), o = BLOCK * (bk / BLOCK) * pitch + tf.x0 + BLOCK * (bk % BLOCK);
        const V T = T_loop;
        store_block(band.last() + o, pitch, last_loop);
        for (int ch = 0; ch < 3; ++ch) store_block(band.plane(ch) + o, pitch, acc[ch] + T * bg[ch]);
        for (int ch = 3; ch < F; ++ch) store_block(band.plane(ch) + o, pitch, acc[ch]);
        store_block(band.plane(F) + o, pitch, T);
        store_block(band.plane(F + 1) + o, pitch, S(1) - T);
      }
    }
    band.flush();
  });
  timer.lap("raster");
  timer.report("forward");
  return {0, {color_t, chan_t, alpha_t, depth_t, normal_t, plane_t, means2d_t, radii_t, geom_t, feats_t, offsets_t,
             tile_ids_t, tile_hits_t, tfinal_t, last_t}};
}

// The gradients of one Gaussian (or 16) w.r.t. its position, rotation, scale and colour coefficients.
template <typename T>
struct GaussGrad {
  T dmean[3], dquat[4], dscale[3], dco[48];  // dco: [(degree + 1)^2][3], or rgb [3] when sh_degree < 0
};

// Backward of the projection: from d(screen-space record: mx, my, conic A, B, C) and d(blended features: rgb,
// depth, normal, plane distance) to the 3D parameters. Opacity and extra channels pass straight through (caller).
template <typename T>
inline void project_one_backward(const Params<typename Num<T>::S>& P, const Camera<typename Num<T>::S>& cam,
                                 const GaussIn<T>& in, const ProjOne<T>& o, const T* gg, const T* grgb, T gdepth,
                                 const T* gnormal, T gplane, GaussGrad<T>& out) {
  using S = typename Num<T>::S;
  const S* R = cam.R;
  const T zero = splat<T>(S(0));
  T dmc[3] = {zero, zero, zero};
  T dm[3] = {zero, zero, zero};  // direct d/d(world mean), from the SH direction

  if (P.sh_degree >= 0) {
    const int nb = (P.sh_degree + 1) * (P.sh_degree + 1);
    T drgb[3];
    for (int ch = 0; ch < 3; ++ch) drgb[ch] = sel(ge(o.raw[ch], S(0)), grgb[ch], zero);
    for (int k = 0; k < nb; ++k)
      for (int ch = 0; ch < 3; ++ch) out.dco[3 * k + ch] = o.basis[k] * drgb[ch];
    if (P.sh_degree > 0) {
      T db[48], basis[16];
      sh_basis(P.sh_degree, o.dir, basis, db);
      T ddir[3] = {zero, zero, zero};
      for (int k = 1; k < nb; ++k) {
        const T s = in.co[3 * k] * drgb[0] + in.co[3 * k + 1] * drgb[1] + in.co[3 * k + 2] * drgb[2];
        for (int r = 0; r < 3; ++r) ddir[r] += s * db[3 * k + r];
      }
      const T dd = o.dir[0] * ddir[0] + o.dir[1] * ddir[1] + o.dir[2] * ddir[2];
      for (int r = 0; r < 3; ++r) dm[r] = (ddir[r] - o.dir[r] * dd) / o.dnorm;
    }
  } else {
    for (int ch = 0; ch < 3; ++ch) out.dco[ch] = grgb[ch];
  }
  dmc[2] += gdepth;
  // plane = |n . mc| (torch's abs: gradient sign(n . mc))
  const T sgn = sel(gt(o.nm, S(0)), splat<T>(S(1)), sel(lt(o.nm, S(0)), splat<T>(S(-1)), zero));
  T dn[3];
  for (int r = 0; r < 3; ++r) {
    dn[r] = gnormal[r] + gplane * sgn * o.mc[r];
    dmc[r] += gplane * sgn * o.normal[r];
  }
  // normal = flip * R_view @ Rq[:, axis]
  T dRq[9];
  for (int r = 0; r < 3; ++r) {
    const T d = o.flip * (R[r] * dn[0] + R[3 + r] * dn[1] + R[6 + r] * dn[2]);
    for (int col = 0; col < 3; ++col) dRq[3 * r + col] = sel(o.axis[col], d, zero);
  }

  // Screen space: mean2d and conic.
  const T x = o.mc[0], y = o.mc[1], z = o.mc[2];
  const T rz = 1 / z, rz2 = rz * rz, rz3 = rz2 * rz;
  dmc[0] += cam.fx * rz * gg[0];
  dmc[1] += cam.fy * rz * gg[1];
  dmc[2] += -cam.fx * x * rz2 * gg[0] - cam.fy * y * rz2 * gg[1];
  const T det2 = o.det * o.det, a = o.a, b = o.b, c = o.c;
  const T dA = gg[2], dB = gg[3], dC = gg[4];
  // conic = (c, -b, a) / det, det = a c - b^2
  const T da = (-c * c * dA + b * c * dB - b * b * dC) / det2;
  const T dbb = (2 * b * c * dA - (o.det + 2 * b * b) * dB + 2 * a * b * dC) / det2;
  const T dc = (-b * b * dA + a * b * dB - a * a * dC) / det2;
  // cov2d = J cov_c J^T: G2 = [[da, db/2], [db/2, dc]]; d cov_c = J^T G2 J; dJ = 2 G2 J cov_c
  const T G2[4] = {da, dbb * S(0.5), dbb * S(0.5), dc};
  const T* J = o.J;
  T dcov[9];
  for (int r = 0; r < 3; ++r)
    for (int col = 0; col < 3; ++col)
      dcov[3 * r + col] = J[r] * (G2[0] * J[col] + G2[1] * J[3 + col]) + J[3 + r] * (G2[2] * J[col] + G2[3] * J[3 + col]);
  T JC[6], dJ[6];
  for (int r = 0; r < 2; ++r)
    for (int col = 0; col < 3; ++col)
      JC[3 * r + col] = J[3 * r] * o.cov_c[col] + J[3 * r + 1] * o.cov_c[3 + col] + J[3 * r + 2] * o.cov_c[6 + col];
  for (int r = 0; r < 2; ++r)
    for (int col = 0; col < 3; ++col) dJ[3 * r + col] = 2 * (G2[2 * r] * JC[col] + G2[2 * r + 1] * JC[3 + col]);
  dmc[2] += -cam.fx * rz2 * dJ[0] - cam.fy * rz2 * dJ[4];
  // Where the projected x (y) is clamped to the field of view, tx (ty) does not follow the mean's x (y).
  dmc[0] += sel(o.clip_x, zero, -cam.fx * rz2 * dJ[2]);
  dmc[2] += sel(o.clip_x, cam.fx * o.tx * rz3 * dJ[2], 2 * cam.fx * o.tx * rz3 * dJ[2]);
  dmc[1] += sel(o.clip_y, zero, -cam.fy * rz2 * dJ[5]);
  dmc[2] += sel(o.clip_y, cam.fy * o.ty * rz3 * dJ[5], 2 * cam.fy * o.ty * rz3 * dJ[5]);
  // cov_c = M M^T, M = R_view Rq S: dM = 2 dcov M; d(Rq S) = R_view^T dM
  T dM[9];
  for (int r = 0; r < 3; ++r)
    for (int col = 0; col < 3; ++col)
      dM[3 * r + col] =
          2 * (dcov[3 * r] * o.M_[col] + dcov[3 * r + 1] * o.M_[3 + col] + dcov[3 * r + 2] * o.M_[6 + col]);
  const T* s = in.s;
  T* ds = out.dscale;
  ds[0] = ds[1] = ds[2] = zero;
  for (int r = 0; r < 3; ++r)
    for (int col = 0; col < 3; ++col) {
      const T dRS = R[r] * dM[col] + R[3 + r] * dM[3 + col] + R[6 + r] * dM[6 + col];
      dRq[3 * r + col] += dRS * s[col];
      ds[col] += dRS * o.Rq[3 * r + col];
    }
  // Rq(q / |q|)
  const T* q = in.q;
  const T w = q[0] * o.inv_qnorm, qx = q[1] * o.inv_qnorm, qy = q[2] * o.inv_qnorm, qz = q[3] * o.inv_qnorm;
  const T* d = dRq;
  T dqn[4];
  dqn[0] = 2 * (-qz * d[1] + qy * d[2] + qz * d[3] - qx * d[5] - qy * d[6] + qx * d[7]);
  dqn[1] = 2 * (qy * d[1] + qz * d[2] + qy * d[3] - 2 * qx * d[4] - w * d[5] + qz * d[6] + w * d[7] - 2 * qx * d[8]);
  dqn[2] = 2 * (-2 * qy * d[0] + qx * d[1] + w * d[2] + qx * d[3] + qz * d[5] - w * d[6] + qz * d[7] - 2 * qy * d[8]);
  dqn[3] = 2 * (-2 * qz * d[0] - w * d[1] + qx * d[2] + w * d[3] - 2 * qz * d[4] + qy * d[5] + qx * d[6] + qy * d[7]);
  const T qn[4] = {w, qx, qy, qz};
  const T dot = qn[0] * dqn[0] + qn[1] * dqn[1] + qn[2] * dqn[2] + qn[3] * dqn[3];
  for (int r = 0; r < 4; ++r) out.dquat[r] = (dqn[r] - qn[r] * dot) * o.inv_qnorm;
  // mc = R_view m + t
  for (int r = 0; r < 3; ++r) out.dmean[r] = R[r] * dmc[0] + R[3 + r] * dmc[1] + R[6 + r] * dmc[2] + dm[r];
}

// One tile's backward state: per block, the transmittance (walked back to front), the colour-and-more accumulated
// behind the current Gaussian (Racc), the forward's last contributor per pixel, and the upstream gradients.
template <typename S>
struct TileState {
  TileFrame<S> frame;
  VF<S> T[TILE], Racc[TILE];
  VM<S> last[TILE];
  VM<S> block_last;  // lane b: max of last over block b
  const VF<S>* gpix;  // [F][TILE] upstream gradient of each feature, per block
};

// The backward of one Gaussian (position kk in the tile's list) over the tile's blocks: updates T and Racc, and
// fills acc with its per-lane gradient sums (GRAD_GEOM screen-space terms, then the F features). hit: the blocks it
// meets (the forward's blocks_hit). Returns false if it contributed to no pixel (acc is then untouched). NF > 0
// fixes F at compile time (unrolled loops).
template <typename S, int NF>
inline bool backward_gaussian(int F_any, TileState<S>& ts, const S* g, const S* f, int kk, uint32_t hit, VF<S>* acc) {
  using V = VF<S>;
  using Mk = VM<S>;
  const int F = NF > 0 ? NF : F_any;
  const TileFrame<S>& tf = ts.frame;
  const S mx = g[0], my = g[1], A = g[2], B = g[3], Cc = g[4], op = g[5];
  const Quadratic<S> quad = Quadratic<S>::of_conic(A, B, Cc);
  const Mk kv = Mk{} + kk;
  // Per-lane sums over the blocks of dx dp, dy dp, dx^2 dp, dx dy dp, dy^2 dp (dp = d/d(power)) and of e dalpha:
  // the screen-space gradients follow from them once per Gaussian.
  const V zero = V{} + S(0);
  V sum_x = zero, sum_y = zero, sum_xx = zero, sum_xy = zero, sum_yy = zero, sum_op = zero;
  // The blocks it contributes to and its blending weight on each: the feature gradients are summed from them
  // after the blocks (F accumulators live through the blocks would not fit in registers).
  int used_blocks[TILE];
  V block_weight[TILE];
  int nused = 0;
  // The blocks it meets that have a pixel it may have contributed to; their exponentials first, in a loop without
  // branches, so that the blocks' exp2 chains overlap instead of each waiting behind the previous block's branch.
  int hit_blocks[TILE];
  V hit_t[TILE], hit_e[TILE];
  int nhit = 0;
  for (uint32_t bits = hit & lane_bits(lt(kv, ts.block_last)); bits != 0; bits &= bits - 1) {
    const int b = __builtin_ctz(bits);
    const V t = quad.eval(tf.px[b] - mx, tf.py[b] - my);
    hit_blocks[nhit] = b;
    hit_t[nhit] = t;
    hit_e[nhit++] = vexp2(vmax(t, S(EXP2_FLOOR)));
  }
  for (int h = 0; h < nhit; ++h) {
    const int b = hit_blocks[h];
    const V t = hit_t[h], e = hit_e[h];
    const V ae = op * e;
    const V a = vmin(ae, S(ALPHA_MAX));
    const Mk ok = le(t, S(0)) & ge(a, S(ALPHA_MIN)) & lt(kv, ts.last[b]);
    if (!any_lane(ok)) continue;
    const V inv_om = vrecip(S(1) - a);
    const V Tb = sel(ok, ts.T[b] * inv_om, ts.T[b]);  // transmittance in front of this Gaussian
    const V aa = sel(ok, a, zero);
    const V wgt = aa * Tb;
    used_blocks[nused] = b;
    block_weight[nused++] = wgt;
    // g . f for this Gaussian, in four partial sums: one chain of F dependent FMAs would take F x 4 cycles.
    const V* gpb = ts.gpix + b;
    V gf4[4] = {zero, zero, zero, zero};
#pragma GCC unroll 32
    for (int ch = 0; ch < F; ++ch) gf4[ch & 3] += gpb[ch * TILE] * f[ch];
    const V gf = (gf4[0] + gf4[1]) + (gf4[2] + gf4[3]);
    const V dal = sel(ok, Tb * gf - ts.Racc[b] * inv_om, zero);
    ts.Racc[b] += wgt * gf;
    ts.T[b] = Tb;
    const Mk unclamped = le(ae, S(ALPHA_MAX));
    const V dp = sel(unclamped, aa * dal, zero);  // d/d(power)
    const V dx = tf.px[b] - mx, dy = tf.py[b] - my;
    const V xdp = dx * dp, ydp = dy * dp;
    sum_x += xdp;
    sum_y += ydp;
    sum_xx += dx * xdp;
    sum_xy += dy * xdp;
    sum_yy += dy * ydp;
    sum_op += sel(unclamped, e * dal, zero);
  }
  if (nused == 0) return false;
  // power = -(A dx^2 + C dy^2) / 2 - B dx dy, dx = px - mx, dy = py - my
  acc[0] = A * sum_x + B * sum_y;
  acc[1] = Cc * sum_y + B * sum_x;
  acc[2] = S(-0.5) * sum_xx;
  acc[3] = -sum_xy;
  acc[4] = S(-0.5) * sum_yy;
  acc[5] = sum_op;
  // d/d(feature) = sum over its pixels of weight x upstream gradient.
  weighted_sums<NF, S>(block_weight, nused, F, [&](int i) { return PlanarBlock<S>{ts.gpix + used_blocks[i]}; },
                       acc + GRAD_GEOM);
  return true;
}

template <typename S>
std::vector<torch::Tensor> backward_impl(const Params<S>& P, const Camera<S>& cam, torch::TensorOptions fopt,
                                         const torch::Tensor& geom_t, const torch::Tensor& feats_t,
                                         const torch::Tensor& offsets_t, const torch::Tensor& tile_ids_t,
                                         const torch::Tensor& tile_hits_t,
                                         const torch::Tensor& tfinal_t, const torch::Tensor& last_t,
                                         const std::vector<torch::Tensor>& grads_in) {
  Timer timer;
  auto& ws = workspace<S>();
  const int64_t N = P.N;
  const int F = P.F, C = P.C, W = cam.W, H = cam.H;
  const int ntiles = cam.tiles_x * cam.tiles_y;
  const int nthreads = at::get_num_threads();
  const int G = (GRAD_GEOM + F + TILE - 1) / TILE * TILE;  // per-Gaussian gradient row, padded to whole vectors
  const S* geom = geom_t.data_ptr<S>();
  const S* feats = feats_t.data_ptr<S>();
  const int32_t* offsets = offsets_t.data_ptr<int32_t>();
  const int32_t* tile_ids = tile_ids_t.data_ptr<int32_t>();
  const int16_t* tile_hits = tile_hits_t.data_ptr<int16_t>();
  const S* tfinal = tfinal_t.data_ptr<S>();
  const int32_t* lastp = last_t.data_ptr<int32_t>();
  // Upstream gradients as autograd gives them: color [3,H,W], channels [C,H,W], alpha, depth, normal [3,H,W], plane.
  const GradImage<S> g_color(grads_in[0]), g_chan(grads_in[1]), g_alpha(grads_in[2]), g_depth(grads_in[3]),
      g_normal(grads_in[4]), g_plane(grads_in[5]);
  const S bg[3] = {P.background[0], P.background[1], P.background[2]};

  ws.grads.resize(static_cast<size_t>(nthreads) * N * G);
  ws.seen.resize(static_cast<size_t>(nthreads) * N);
  S* gbuf_all = ws.grads.data();
  uint8_t* seen_all = ws.seen.data();
  timer.lap("setup");

  TwoEndedQueue tiles(ntiles);
  std::vector<uint8_t> used(nthreads, 0);  // which per-thread buffers hold this call's gradients
  pool().run(nthreads, [&](int t) {
    using V = VF<S>;
    using Mk = VM<S>;
    used[t] = 1;
    // Rows are written on a Gaussian's first touch and added to after, so the buffer is never zero-filled.
    S* gbuf = gbuf_all + static_cast<size_t>(t) * N * G;
    uint8_t* seen = seen_all + static_cast<size_t>(t) * N;
    std::memset(seen, 0, static_cast<size_t>(N));
    std::vector<V> gpix(static_cast<size_t>(F) * TILE);  // [F][block] upstream gradient of each feature
    // Per-lane sums for one Gaussian: screen-space record (GRAD_GEOM), then features; the padding stays zero.
    std::vector<V> dacc(G, V{} + S(0));
    TileState<S> tile;
    tile.gpix = gpix.data();
    TileFrame<S>& tf = tile.frame;
    V *T = tile.T, *Racc = tile.Racc;
    Mk* last = tile.last;
    for (int64_t tIdx; tiles.next(t, tIdx);) {
      const int tx = tIdx % cam.tiles_x, ty = tIdx / cam.tiles_x;
      tf.set(tx * TILE, ty * TILE, std::min(TILE, W - tx * TILE), std::min(TILE, H - ty * TILE));
      int max_last = 0;
      for (int bk = 0; bk < TILE; ++bk) {
        // Lanes outside the image stay inert: T = 1, last = 0 (no Gaussian counts), zero upstream gradient.
        T[bk] = V{} + S(1);
        last[bk] = Mk{} + 0;
        Racc[bk] = V{} + S(0);
        V* gp = gpix.data() + bk;
        for (int ch = 0; ch < F; ++ch) gp[ch * TILE] = V{} + S(0);
        const int bw = tf.bw[bk], bh = tf.bh[bk];
        int block_last = 0;
        if (bw > 0 && bh > 0) {
          const int64_t o = tf.offset(bk, W);
          for (int r = 0; r < bh; ++r)
            for (int c = 0; c < bw; ++c) {
              const int32_t lp = lastp[o + r * W + c];
              last[bk][BLOCK * r + c] = lp;
              block_last = std::max(block_last, lp);
            }
          load_block(T[bk], tfinal + o, W, bw, bh);
          const int x = tf.x0 + BLOCK * (bk % BLOCK), y = tf.y0 + BLOCK * (bk / BLOCK);
          if (g_color)
            for (int ch = 0; ch < 3; ++ch) g_color.load(gp[ch * TILE], ch, x, y, bw, bh);
          if (g_chan)
            for (int ch = 0; ch < C; ++ch) g_chan.load(gp[(3 + ch) * TILE], ch, x, y, bw, bh);
          if (g_depth) g_depth.load(gp[(3 + C) * TILE], 0, x, y, bw, bh);
          if (g_normal)
            for (int r3 = 0; r3 < 3; ++r3) g_normal.load(gp[(4 + C + r3) * TILE], r3, x, y, bw, bh);
          if (g_plane) g_plane.load(gp[(7 + C) * TILE], 0, x, y, bw, bh);
          V gbg = V{} + S(0);  // d/d(final T): background colour and alpha = 1 - T
          if (g_alpha) g_alpha.load(gbg, 0, x, y, bw, bh), gbg = -gbg;
          for (int ch = 0; ch < 3; ++ch) gbg += gp[ch * TILE] * bg[ch];
          Racc[bk] = T[bk] * gbg;
        }
        tile.block_last[bk] = block_last;
        max_last = std::max(max_last, block_last);
      }
      const int begin = offsets[tIdx];
      for (int kk = max_last - 1; kk >= 0; --kk) {
        if (kk >= 8) {  // the records are scattered: fetch those of the Gaussian 8 steps ahead now
          const int64_t ahead = tile_ids[begin + kk - 8];
          __builtin_prefetch(geom + GEOM * ahead);
          const char* fa = reinterpret_cast<const char*>(feats + static_cast<int64_t>(F) * ahead);
          __builtin_prefetch(fa);
          __builtin_prefetch(fa + F * sizeof(S) - 1);
          const char* ga = reinterpret_cast<const char*>(gbuf + static_cast<size_t>(ahead) * G);
          for (size_t b = 0; b < G * sizeof(S); b += 64) __builtin_prefetch(ga + b, 1);
        }
        const int64_t id = tile_ids[begin + kk];
        const uint32_t hit = static_cast<uint16_t>(tile_hits[begin + kk]);
        const bool touched = with_feature_count(F, [&](auto nf) {
          return backward_gaussian<S, nf()>(F, tile, geom + GEOM * id, feats + static_cast<int64_t>(F) * id, kk, hit,
                                            dacc.data());
        });
        if (!touched) continue;
        S* out = gbuf + static_cast<size_t>(id) * G;
        const bool first = !seen[id];
        seen[id] = 1;
        for (int q = 0; q < G; q += TILE) {
          V sum = transpose_sum<S>(dacc.data() + q);
          if (!first) {
            V prev;
            std::memcpy(&prev, out + q, sizeof(V));
            sum += prev;
          }
          std::memcpy(out + q, &sum, sizeof(V));
        }
      }
    }
  });
  timer.lap("raster");

  // Written once each below: the gradients of a Gaussian, or zeros where it has none.
  const int KC = P.sh_degree >= 0 ? 3 * P.K : 3;
  auto dmeans_t = torch::empty({N, 3}, fopt);
  auto dquats_t = torch::empty({N, 4}, fopt);
  auto dscales_t = torch::empty({N, 3}, fopt);
  auto dopac_t = torch::empty({N}, fopt);
  torch::Tensor dcolors_t = P.sh_degree >= 0 ? torch::empty({N, P.K, 3}, fopt) : torch::empty({N, 3}, fopt);
  auto dchan_t = torch::empty({N, C}, fopt);
  auto dmeans2d_t = torch::empty({N, 2}, fopt);
  S *dmeans = dmeans_t.data_ptr<S>(), *dquats = dquats_t.data_ptr<S>(), *dscales = dscales_t.data_ptr<S>();
  S *dopac = dopac_t.data_ptr<S>(), *dcolors = dcolors_t.data_ptr<S>(), *dchan = dchan_t.data_ptr<S>();
  S* dmeans2d = dmeans2d_t.data_ptr<S>();
  // Per Gaussian: the sum of the threads' screen-space gradients, then the projection's backward (16 Gaussians
  // per step in float, as in the forward). Each output row is written once: gradients, or zeros.
  using T = std::conditional_t<std::is_same_v<S, float>, VF<float>, S>;
  constexpr int L = Num<T>::L;
  parallel_chunks(nthreads, N, 1024, [&](int64_t c0, int64_t c1) {
    auto zero = [](S* p, int64_t i, int width) { std::memset(p + i * width, 0, sizeof(S) * width); };
    std::vector<S> sums(static_cast<size_t>(L) * G);  // [lane][G]
    for (int64_t i0 = c0; i0 < c1; i0 += L) {
      const int n = static_cast<int>(std::min<int64_t>(L, c1 - i0));
      bool has[L], any = false;
      for (int l = 0; l < n; ++l) {
        const int64_t i = i0 + l;
        S* sum = sums.data() + static_cast<size_t>(l) * G;
        std::fill(sum, sum + G, S(0));
        has[l] = false;  // no tile touched it: its gradients are zero
        for (int t = 0; t < nthreads; ++t) {
          if (!used[t] || !seen_all[static_cast<size_t>(t) * N + i]) continue;
          has[l] = true;
          const S* src = gbuf_all + (static_cast<size_t>(t) * N + i) * G;
#pragma GCC ivdep
          for (int q = 0; q < G; ++q) sum[q] += src[q];
        }
        dmeans2d[2 * i] = sum[0];
        dmeans2d[2 * i + 1] = sum[1];
        any = any || has[l];
      }
      GaussIn<T> in;
      ProjOne<T> o;
      GaussGrad<T> gr;
      bool live_lane[L] = {};
      if (any) {
        gather_inputs(P, i0, n, in);
        project_one(P, cam, in, o);
        mask_lanes(o.live, live_lane);
        auto g = [&](int q) { return gather<T>(sums.data(), 0, n, G, q); };
        const T gg[5] = {g(0), g(1), g(2), g(3), g(4)};
        const T grgb[3] = {g(GRAD_GEOM), g(GRAD_GEOM + 1), g(GRAD_GEOM + 2)};
        const T gnormal[3] = {g(GRAD_GEOM + 4 + C), g(GRAD_GEOM + 5 + C), g(GRAD_GEOM + 6 + C)};
        project_one_backward(P, cam, in, o, gg, grgb, g(GRAD_GEOM + 3 + C), gnormal, g(GRAD_GEOM + 7 + C), gr);
      }
      const int ncoef = P.sh_degree >= 0 ? 3 * (P.sh_degree + 1) * (P.sh_degree + 1) : 3;
      bool colors_done = false;  // dcolors rows of all 16 lanes written at once: transposed, not lane by lane
      if constexpr (L == TILE) {
        if (n == TILE && KC % TILE == 0) {
          VM<float> keep;
          for (int l = 0; l < L; ++l) keep[l] = has[l] && live_lane[l] ? -1 : 0;
          for (int c0 = 0; c0 < KC; c0 += TILE) {
            T block[TILE];
            for (int c = 0; c < TILE; ++c) block[c] = any && c0 + c < ncoef ? sel(keep, gr.dco[c0 + c], T{} + S(0)) : T{} + S(0);
            transpose16(block);
            for (int l = 0; l < L; ++l) store_vf(dcolors + (i0 + l) * KC + c0, block[l]);
          }
          colors_done = true;
        }
      }
      for (int l = 0; l < n; ++l) {
        const int64_t i = i0 + l;
        if (!has[l] || !live_lane[l]) {
          zero(dmeans, i, 3), zero(dquats, i, 4), zero(dscales, i, 3), zero(dopac, i, 1), zero(dchan, i, C);
          if (!colors_done) zero(dcolors, i, KC);
          continue;
        }
        const S* sum = sums.data() + static_cast<size_t>(l) * G;
        dopac[i] = sum[5];
        for (int ch = 0; ch < C; ++ch) dchan[static_cast<int64_t>(C) * i + ch] = sum[GRAD_GEOM + 3 + ch];
        for (int r = 0; r < 3; ++r) dmeans[3 * i + r] = lane(gr.dmean[r], l);
        for (int r = 0; r < 4; ++r) dquats[4 * i + r] = lane(gr.dquat[r], l);
        for (int r = 0; r < 3; ++r) dscales[3 * i + r] = lane(gr.dscale[r], l);
        if (colors_done) continue;
        S* dco = dcolors + static_cast<int64_t>(KC) * i;
        for (int q = 0; q < ncoef; ++q) dco[q] = lane(gr.dco[q], l);
        std::fill(dco + ncoef, dco + KC, S(0));  // coefficients above the active degree
      }
    }
  });
  timer.lap("project");
  timer.report("backward");
  return {dmeans_t, dquats_t, dscales_t, dopac_t, dcolors_t, dchan_t, dmeans2d_t};
}

template <typename S>
Params<S> make_params(const torch::Tensor& means, const torch::Tensor& quats, const torch::Tensor& scales,
                      const torch::Tensor& opac, const torch::Tensor& colors, const torch::Tensor& channels,
                      const torch::Tensor& background, int64_t sh_degree) {
  Params<S> P;
  P.means = means.data_ptr<S>();
  P.quats = quats.data_ptr<S>();
  P.scales = scales.data_ptr<S>();
  P.opac = opac.data_ptr<S>();
  P.colors = colors.data_ptr<S>();
  P.channels = channels.data_ptr<S>();
  P.background = background.data_ptr<S>();
  P.N = means.size(0);
  P.C = static_cast<int>(channels.size(1));
  P.sh_degree = static_cast<int>(sh_degree);
  P.K = sh_degree >= 0 ? static_cast<int>(colors.size(1)) : 1;
  P.F = 3 + P.C + 5;
  return P;
}

std::mutex call_mutex;

void check_inputs(const std::vector<torch::Tensor>& ts) {
  for (auto& t : ts) {
    TORCH_CHECK(t.device().is_cpu(), "langsurf cpu rasterizer: tensors must be on the CPU");
    TORCH_CHECK(t.is_contiguous(), "langsurf cpu rasterizer: tensors must be contiguous");
    TORCH_CHECK(t.scalar_type() == ts[0].scalar_type(), "langsurf cpu rasterizer: mixed dtypes");
  }
}

}  // namespace

// means2d_out: [N, 2], where the projected means are written (and returned), or undefined: a new tensor. The
// autograd function passes the leaf that receives dL/d(means2d), so that no copy (nor a fill of it, both
// multi-threaded torch ops that wake torch's thread pool beside this kernel's) is needed.
std::pair<int64_t, std::vector<torch::Tensor>> rasterize_forward(torch::Tensor means, torch::Tensor quats, torch::Tensor scales,
                                             torch::Tensor opac, torch::Tensor colors, torch::Tensor channels,
                                             torch::Tensor background, torch::Tensor viewmat, torch::Tensor K,
                                             int64_t width, int64_t height, double near, double far,
                                             int64_t sh_degree, torch::Tensor means2d_out) {
  check_inputs({means, quats, scales, opac, colors, channels, background});
  if (means2d_out.defined()) {
    check_inputs({means, means2d_out});
    TORCH_CHECK(means2d_out.dim() == 2 && means2d_out.size(0) == means.size(0) && means2d_out.size(1) == 2,
                "langsurf cpu rasterizer: means2d_out must be [N, 2]");
  }
  std::lock_guard<std::mutex> lock(call_mutex);  // the workspace is shared
  std::pair<int64_t, std::vector<torch::Tensor>> out;
  AT_DISPATCH_FLOATING_TYPES(means.scalar_type(), "rasterize_forward", [&] {
    auto P = make_params<scalar_t>(means, quats, scales, opac, colors, channels, background, sh_degree);
    Camera<scalar_t> cam(viewmat, K, width, height, near, far);
    out = forward_impl<scalar_t>(P, cam, means.options(), means2d_out);
  });
  return out;
}

std::vector<torch::Tensor> rasterize_backward(torch::Tensor means, torch::Tensor quats, torch::Tensor scales,
                                              torch::Tensor opac, torch::Tensor colors, torch::Tensor channels,
                                              torch::Tensor background, torch::Tensor viewmat, torch::Tensor K,
                                              int64_t width, int64_t height, double near, double far,
                                              int64_t sh_degree, torch::Tensor geom, torch::Tensor feats,
                                              torch::Tensor offsets, torch::Tensor tile_ids, torch::Tensor tile_hits,
                                              torch::Tensor tfinal,
                                              torch::Tensor last, std::vector<std::optional<torch::Tensor>> upstream) {
  std::vector<torch::Tensor> grads;  // None (an output not in the loss) becomes an undefined tensor = zero
  for (auto& g : upstream) grads.push_back(g.has_value() ? *g : torch::Tensor());
  check_inputs({means, quats, scales, opac, colors, channels, background, geom, feats, tfinal});
  for (auto& g : grads)  // any strides: GradImage reads them
    TORCH_CHECK(!g.defined() || (g.device().is_cpu() && g.scalar_type() == means.scalar_type()),
                "langsurf cpu rasterizer: upstream gradients must be CPU tensors of the parameters' dtype");
  std::lock_guard<std::mutex> lock(call_mutex);
  std::vector<torch::Tensor> out;
  AT_DISPATCH_FLOATING_TYPES(means.scalar_type(), "rasterize_backward", [&] {
    auto P = make_params<scalar_t>(means, quats, scales, opac, colors, channels, background, sh_degree);
    Camera<scalar_t> cam(viewmat, K, width, height, near, far);
    out = backward_impl<scalar_t>(P, cam, means.options(), geom, feats, offsets, tile_ids, tile_hits, tfinal, last,
                                  grads);
  });
  return out;
}

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("forward", &rasterize_forward, "Gaussian rasterizer forward (CPU), the projected means into the last argument");
  m.def("forward",  // the same, the projected means in a new tensor
        [](torch::Tensor means, torch::Tensor quats, torch::Tensor scales, torch::Tensor opac, torch::Tensor colors,
           torch::Tensor channels, torch::Tensor background, torch::Tensor viewmat, torch::Tensor K, int64_t width,
           int64_t height, double near, double far, int64_t sh_degree) {
          return rasterize_forward(means, quats, scales, opac, colors, channels, background, viewmat, K, width, height,
                                   near, far, sh_degree, torch::Tensor());
        });
  m.def("backward", &rasterize_backward, "Gaussian rasterizer backward (CPU)");
}
