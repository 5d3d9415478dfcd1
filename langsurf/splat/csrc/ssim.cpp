// Fused SSIM on the CPU: forward (mean SSIM, plus the per-pixel partials the backward needs) and backward.
//
// Mirrors langsurf/splat/losses.py::_ssim_torch (the 3DGS SSIM: separable Gaussian blur with zero padding,
// vertical pass then horizontal pass, of the five moments x, y, x², y², xy). Images are [P, H, L] contiguous:
// P planes of H rows of L values, the horizontal neighbour of a value `step` values away. So one kernel reads
// both layouts without a copy: planar [C, H, W] (P = C, L = W, step = 1) and interleaved [H, W, C]
// (P = 1, L = W * C, step = C: the channels of a row blur independently, as their own 1-D signals).
//
// Work goes row by row: an output row's five moments are blurred vertically into padded row buffers, then
// horizontally, then turned into SSIM; everything a row needs stays in L1. Inner loops are fixed-length loops
// over a block of a row that g++ -O3 -march=native vectorises (no intrinsics). Bands of rows are handed out to
// threads; threads = 1 runs on the caller alone (what losses.py asks for: a second thread did not pay, see there).
//
// Backward: s = A B / (C D) with A = 2 mx my + c1, B = 2 sxy + c2, C = mx² + my² + c1, D = sxx + syy + c2;
// the forward stores dS/dmx, dS/dexx and dS/dexy per value; as the blur with symmetric taps and zero padding is
// self-adjoint, dS/dx = blur(dS/dmx) + 2 x blur(dS/dexx) + y blur(dS/dexy).

#include <torch/extension.h>

#include <algorithm>
#include <atomic>
#include <cstdint>
#include <thread>
#include <vector>

#if !defined(LANGSURF_SSIM_C1) || !defined(LANGSURF_SSIM_C2)
#error "build through langsurf/splat/kernels.py: it passes the constants of langsurf/splat/constants.py"
#endif

namespace {

constexpr double C1 = LANGSURF_SSIM_C1;  // langsurf/splat/constants.py
constexpr double C2 = LANGSURF_SSIM_C2;
constexpr int64_t BAND = 8;  // output rows per work item

struct Shape {
  int64_t P, H, L, step, K, R, pad;  // pad = R * step: the zeros each side of a row buffer
};

// A block of a row: 16 floats or 8 doubles. A block's accumulators stay in registers across the taps, so a tap
// costs loads and FMAs only (accumulating whole rows in memory was load/store bound, about 2x slower).
template <typename S>
constexpr int64_t block() {
  return 64 / sizeof(S);
}

// Calls fn(item) for item in [0, n) on up to nt threads (the caller is one of them), items handed out dynamically.
template <typename Fn>
void parallel_items(int64_t nt, int64_t n, const Fn& fn) {
  std::atomic<int64_t> next{0};
  auto work = [&] {
    for (int64_t i; (i = next.fetch_add(1, std::memory_order_relaxed)) < n;) fn(i);
  };
  std::vector<std::thread> helpers;
  for (int64_t t = 1; t < std::min(nt, n); ++t) helpers.emplace_back(work);
  work();
  for (auto& h : helpers) h.join();
}

// `count` row buffers: pad zeros, the row rounded up to whole blocks, pad zeros. Passes write only [0, L) of a
// vertically blurred row, so its padding stays zero; a horizontally blurred row is written in whole blocks.
template <typename S>
struct RowBuffers {
  int64_t stride, pad;
  std::vector<S> data;
  RowBuffers(int count, const Shape& s)
      : stride((s.L + block<S>() - 1) / block<S>() * block<S>() + 2 * s.pad),
        pad(s.pad),
        data(static_cast<size_t>(count * stride), S(0)) {}
  S* padded(int q) { return data.data() + q * stride; }  // [stride]
  S* inner(int q) { return padded(q) + pad; }            // [L]
};

// Horizontal pass over a padded row buffer: out[m] = sum_k taps[k] in[m + k step], whole blocks.
template <typename S>
inline void blur_row(const S* __restrict in, S* __restrict out, const S* __restrict taps, const Shape& s) {
  constexpr int64_t B = block<S>();
  for (int64_t m0 = 0; m0 < s.L; m0 += B) {
    S acc[B] = {};
    for (int64_t k = 0; k < s.K; ++k) {
      const S t = taps[k];
      const S* __restrict src = in + m0 + k * s.step;
      for (int64_t l = 0; l < B; ++l) acc[l] += t * src[l];
    }
    for (int64_t l = 0; l < B; ++l) out[m0 + l] = acc[l];
  }
}

// Vertical pass of the five moments over N values: v = sum over k in [k0, k1) of taps[k] (x, y, x², y², xy) of
// row r0 + k - k0, where x and y point at row r0 and rows are L apart.
template <typename S, int64_t N>
inline void blur_moments(const S* __restrict x, const S* __restrict y, const S* __restrict taps, int64_t k0,
                         int64_t k1, int64_t L, S* __restrict vx, S* __restrict vy, S* __restrict vxx,
                         S* __restrict vyy, S* __restrict vxy) {
  S ax[N] = {}, ay[N] = {}, axx[N] = {}, ayy[N] = {}, axy[N] = {};
  for (int64_t k = k0; k < k1; ++k) {
    const S t = taps[k];
    const S* __restrict xr = x + (k - k0) * L;
    const S* __restrict yr = y + (k - k0) * L;
    for (int64_t l = 0; l < N; ++l) {
      const S a = xr[l], b = yr[l];
      ax[l] += t * a;
      ay[l] += t * b;
      axx[l] += t * (a * a);
      ayy[l] += t * (b * b);
      axy[l] += t * (a * b);
    }
  }
  for (int64_t l = 0; l < N; ++l) vx[l] = ax[l], vy[l] = ay[l], vxx[l] = axx[l], vyy[l] = ayy[l], vxy[l] = axy[l];
}

// Vertical pass of the three partials, as blur_moments.
template <typename S, int64_t N>
inline void blur_partials(const S* __restrict a, const S* __restrict b, const S* __restrict c,
                          const S* __restrict taps, int64_t k0, int64_t k1, int64_t L, S* __restrict va,
                          S* __restrict vb, S* __restrict vc) {
  S aa[N] = {}, ab[N] = {}, ac[N] = {};
  for (int64_t k = k0; k < k1; ++k) {
    const S t = taps[k];
    const int64_t o = (k - k0) * L;
    for (int64_t l = 0; l < N; ++l) {
      aa[l] += t * a[o + l];
      ab[l] += t * b[o + l];
      ac[l] += t * c[o + l];
    }
  }
  for (int64_t l = 0; l < N; ++l) va[l] = aa[l], vb[l] = ab[l], vc[l] = ac[l];
}

// SSIM of one row from its blurred moments; with GRAD, also dS/dmx, dS/dexx, dS/dexy (without the 1/n).
template <typename S, bool GRAD>
inline void ssim_row(const S* __restrict mx, const S* __restrict my, const S* __restrict exx, const S* __restrict eyy,
                     const S* __restrict exy, S* __restrict out, S* __restrict gmx, S* __restrict gexx,
                     S* __restrict gexy, int64_t n) {
  const S c1 = static_cast<S>(C1), c2 = static_cast<S>(C2);
  for (int64_t m = 0; m < n; ++m) {
    const S ux = mx[m], uy = my[m];
    const S sxx = exx[m] - ux * ux, syy = eyy[m] - uy * uy, sxy = exy[m] - ux * uy;
    const S A = 2 * ux * uy + c1, B = 2 * sxy + c2;
    const S C = ux * ux + uy * uy + c1, D = sxx + syy + c2;
    const S inv = 1 / (C * D);
    const S val = A * B * inv;
    out[m] = val;
    if (GRAD) {
      const S dA = B * inv, dB = A * inv, dC = -val / C, dD = -val / D;
      gmx[m] = 2 * uy * (dA - dB) + 2 * ux * (dC - dD);
      gexx[m] = dD;
      gexy[m] = 2 * dB;
    }
  }
}

// Sum of a row in independent lanes (a plain float reduction does not vectorise without -ffast-math).
template <typename S>
inline double sum_row(const S* __restrict v, int64_t n) {
  constexpr int64_t B = block<S>();
  S acc[B] = {};
  int64_t m = 0;
  for (; m + B <= n; m += B)
    for (int64_t l = 0; l < B; ++l) acc[l] += v[m + l];
  double total = 0;
  for (; m < n; ++m) total += v[m];
  for (int64_t l = 0; l < B; ++l) total += acc[l];
  return total;
}

// Taps k whose input row i + k - R exists (zero padding: the others add nothing).
inline void live_taps(const Shape& s, int64_t i, int64_t& k0, int64_t& k1) {
  k0 = std::max<int64_t>(0, s.R - i);
  k1 = std::min<int64_t>(s.K, s.H + s.R - i);
}

// Rows [i0, i1) of plane p: returns their SSIM sum; fills the partials' rows when gmx is given.
template <typename S>
double forward_band(const S* x, const S* y, const S* taps, const Shape& s, int64_t p, int64_t i0, int64_t i1,
                    S* gmx, S* gexx, S* gexy) {
  constexpr int64_t B = block<S>();
  RowBuffers<S> v(5, s);  // one row's moments blurred vertically
  RowBuffers<S> h(6, s);  // then horizontally, and the row's SSIM
  double total = 0;
  for (int64_t i = i0; i < i1; ++i) {
    int64_t k0, k1;
    live_taps(s, i, k0, k1);
    const int64_t o0 = (p * s.H + i + k0 - s.R) * s.L;
    int64_t m = 0;
    for (; m + B <= s.L; m += B)
      blur_moments<S, B>(x + o0 + m, y + o0 + m, taps, k0, k1, s.L, v.inner(0) + m, v.inner(1) + m, v.inner(2) + m,
                         v.inner(3) + m, v.inner(4) + m);
    for (; m < s.L; ++m)
      blur_moments<S, 1>(x + o0 + m, y + o0 + m, taps, k0, k1, s.L, v.inner(0) + m, v.inner(1) + m, v.inner(2) + m,
                         v.inner(3) + m, v.inner(4) + m);
    for (int q = 0; q < 5; ++q) blur_row(v.padded(q), h.inner(q), taps, s);
    const int64_t o = (p * s.H + i) * s.L;
    if (gmx != nullptr)
      ssim_row<S, true>(h.inner(0), h.inner(1), h.inner(2), h.inner(3), h.inner(4), h.inner(5), gmx + o, gexx + o,
                        gexy + o, s.L);
    else
      ssim_row<S, false>(h.inner(0), h.inner(1), h.inner(2), h.inner(3), h.inner(4), h.inner(5), nullptr, nullptr,
                         nullptr, s.L);
    total += sum_row(h.inner(5), s.L);
  }
  return total;
}

// Rows [i0, i1) of plane p of dx = scale (blur(gmx) + 2 x blur(gexx) + y blur(gexy)).
template <typename S>
void backward_band(const S* x, const S* y, const S* gmx, const S* gexx, const S* gexy, const S* taps, S scale,
                   const Shape& s, int64_t p, int64_t i0, int64_t i1, S* dx) {
  constexpr int64_t B = block<S>();
  RowBuffers<S> v(3, s), h(3, s);
  for (int64_t i = i0; i < i1; ++i) {
    int64_t k0, k1;
    live_taps(s, i, k0, k1);
    const int64_t o0 = (p * s.H + i + k0 - s.R) * s.L;
    int64_t m = 0;
    for (; m + B <= s.L; m += B)
      blur_partials<S, B>(gmx + o0 + m, gexx + o0 + m, gexy + o0 + m, taps, k0, k1, s.L, v.inner(0) + m,
                          v.inner(1) + m, v.inner(2) + m);
    for (; m < s.L; ++m)
      blur_partials<S, 1>(gmx + o0 + m, gexx + o0 + m, gexy + o0 + m, taps, k0, k1, s.L, v.inner(0) + m,
                          v.inner(1) + m, v.inner(2) + m);
    for (int q = 0; q < 3; ++q) blur_row(v.padded(q), h.inner(q), taps, s);
    const int64_t o = (p * s.H + i) * s.L;
    const S* __restrict b0 = h.inner(0);
    const S* __restrict b1 = h.inner(1);
    const S* __restrict b2 = h.inner(2);
    const S* __restrict xr = x + o;
    const S* __restrict yr = y + o;
    S* __restrict out = dx + o;
    for (int64_t m2 = 0; m2 < s.L; ++m2) out[m2] = scale * (b0[m2] + 2 * xr[m2] * b1[m2] + yr[m2] * b2[m2]);
  }
}

Shape shape_of(const torch::Tensor& x, const torch::Tensor& taps, int64_t step) {
  TORCH_CHECK(x.dim() == 3 && x.is_contiguous(), "ssim: images must be contiguous [P, H, L]");
  TORCH_CHECK(taps.dim() == 1 && taps.size(0) % 2 == 1 && taps.is_contiguous(), "ssim: taps must be [K], K odd");
  TORCH_CHECK(taps.scalar_type() == x.scalar_type(), "ssim: taps must have the images' dtype");
  TORCH_CHECK(step >= 1 && x.size(2) % step == 0, "ssim: step must divide the row length");
  Shape s{x.size(0), x.size(1), x.size(2), step, taps.size(0), taps.size(0) / 2, 0};
  s.pad = s.R * s.step;
  return s;
}

// Returns (mean SSIM [], partials [3, P, H, L]: dS/dmx, dS/dexx, dS/dexy per value, empty without need_grad).
std::vector<torch::Tensor> ssim_forward(const torch::Tensor& x, const torch::Tensor& y, const torch::Tensor& taps,
                                        int64_t step, bool need_grad, int64_t threads) {
  const Shape s = shape_of(x, taps, step);
  TORCH_CHECK(y.sizes() == x.sizes() && y.is_contiguous() && y.scalar_type() == x.scalar_type(),
              "ssim: pred and target must be contiguous and match in shape and dtype");
  auto partials = torch::empty({need_grad ? 3 : 0, s.P, s.H, s.L}, x.options());
  const int64_t nb = (s.H + BAND - 1) / BAND;
  std::vector<double> sums(static_cast<size_t>(s.P * nb), 0.0);
  AT_DISPATCH_FLOATING_TYPES(x.scalar_type(), "ssim_forward", [&] {
    const scalar_t* xp = x.data_ptr<scalar_t>();
    const scalar_t* yp = y.data_ptr<scalar_t>();
    const scalar_t* tp = taps.data_ptr<scalar_t>();
    scalar_t* g = need_grad ? partials.data_ptr<scalar_t>() : nullptr;
    const int64_t n = x.numel();
    parallel_items(threads, s.P * nb, [&](int64_t item) {
      const int64_t p = item / nb, i0 = item % nb * BAND, i1 = std::min(s.H, i0 + BAND);
      sums[item] = forward_band<scalar_t>(xp, yp, tp, s, p, i0, i1, g, g ? g + n : nullptr, g ? g + 2 * n : nullptr);
    });
  });
  double total = 0;  // summed in a fixed order, so the result does not depend on the threads
  for (double v : sums) total += v;
  auto mean = torch::full({}, total / static_cast<double>(x.numel()), x.options());
  return {mean, partials};
}

// dL/dx [P, H, L] from dL/dSSIM (grad) and the forward's inputs and partials.
torch::Tensor ssim_backward(double grad, const torch::Tensor& x, const torch::Tensor& y, const torch::Tensor& partials,
                            const torch::Tensor& taps, int64_t step, int64_t threads) {
  const Shape s = shape_of(x, taps, step);
  TORCH_CHECK(partials.dim() == 4 && partials.size(0) == 3 && partials.is_contiguous() &&
                  partials.numel() == 3 * x.numel() && partials.scalar_type() == x.scalar_type(),
              "ssim: partials must be the forward's [3, P, H, L]");
  auto dx = torch::empty_like(x);
  const int64_t nb = (s.H + BAND - 1) / BAND;
  AT_DISPATCH_FLOATING_TYPES(x.scalar_type(), "ssim_backward", [&] {
    const int64_t n = x.numel();
    const scalar_t* g = partials.data_ptr<scalar_t>();
    const auto scale = static_cast<scalar_t>(grad / static_cast<double>(n));
    const scalar_t* xp = x.data_ptr<scalar_t>();
    const scalar_t* yp = y.data_ptr<scalar_t>();
    const scalar_t* tp = taps.data_ptr<scalar_t>();
    scalar_t* out = dx.data_ptr<scalar_t>();
    parallel_items(threads, s.P * nb, [&](int64_t item) {
      const int64_t p = item / nb, i0 = item % nb * BAND, i1 = std::min(s.H, i0 + BAND);
      backward_band<scalar_t>(xp, yp, g, g + n, g + 2 * n, tp, scale, s, p, i0, i1, out);
    });
  });
  return dx;
}

}  // namespace

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("forward", &ssim_forward, "fused SSIM forward (CPU)");
  m.def("backward", &ssim_backward, "fused SSIM backward (CPU)");
}
