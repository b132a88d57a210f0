// The LSTM cell's elementwise update (gates' sigmoid and tanh, the cell state, the output)
// and its backward, each one loop over raw floats instead of ~12 ATen calls: at the paper's
// sizes a training step or an MPC decision is bound by the number of ATen calls, not by
// arithmetic (pipeline.bench step).
//
// The kernels reproduce what ATen computes for the same calls, bit for bit, on float32:
// - sigmoid: ATen's vectorized kernel, 1 / (exp(0 - x) + 1) with SLEEF's exp over blocks of
//   two vectors of the dispatched width (AVX512: 32 floats, AVX2: 16), each row's remainder
//   by the scalar 1 / (1 + expf(-x)); the DEFAULT capability is scalar throughout;
// - tanh: ATen's float tanh is MKL VML's vmsTanh (high accuracy), elementwise whatever the
//   length of the array it is given, so the kernels call it on their own rows;
// - addcmul (a + b c): ATen's AVX2 / AVX512 kernels are compiled with FMA contraction (one
//   rounding), its DEFAULT kernel is not (two); products and sums are IEEE either way.
// Which of these holds is checked once per process against ATen itself (exact()); where it
// does not (another CPU family, a torch without MKL, float64), the callers make the ATen
// calls, as before.  The file is compiled with -ffp-contract=off: each rounding is written out.
#include "loops.h"

// x86-64 only (CELL_X86, loops.h): elsewhere (aarch64's torch has no MKL) capability() is
// kOther, exact() is false, and the vector functions below are never reached

#include <ATen/CPUGeneratorImpl.h>
#include <ATen/Parallel.h>

#include <cmath>
#include <cstdlib>
#include <string>

extern "C" {
// from libtorch_cpu (MKL VML and SLEEF, as ATen itself calls them); weak: absent in a torch
// built without MKL, and then exact() is false
void vmsTanh(int n, const float* a, float* r, long long mode) __attribute__((weak));
#if CELL_X86
__m256 Sleef_expf8_u10(__m256) __attribute__((weak));
__m512 Sleef_expf16_u10(__m512) __attribute__((weak));
#endif
}

namespace cell {
namespace {


enum class Cap { kDefault, kAvx2, kAvx512, kOther };

Cap capability() {
  static const Cap cap = [] {
    const std::string s = at::get_cpu_capability();
#if CELL_X86
    if (s == "AVX512") return Cap::kAvx512;
    if (s == "AVX2") return Cap::kAvx2;
    if (s == "DEFAULT") return Cap::kDefault;
#endif
    return Cap::kOther;
  }();
  return cap;
}

inline float sigmoid_scalar(float x) { return 1.0f / (1.0f + std::exp(-x)); }

#if CELL_X86
__attribute__((target("avx512f"))) int64_t sigmoid_avx512(float* x, int64_t m) {
  int64_t i = 0;
  const __m512 zero = _mm512_setzero_ps(), one = _mm512_set1_ps(1.0f);
  for (; i + 32 <= m; i += 32) {
    for (int64_t k = 0; k < 32; k += 16) {
      __m512 a = Sleef_expf16_u10(_mm512_sub_ps(zero, _mm512_loadu_ps(x + i + k)));
      _mm512_storeu_ps(x + i + k, _mm512_div_ps(one, _mm512_add_ps(a, one)));
    }
  }
  return i;
}

__attribute__((target("avx2,fma"))) int64_t sigmoid_avx2(float* x, int64_t m) {
  int64_t i = 0;
  const __m256 zero = _mm256_setzero_ps(), one = _mm256_set1_ps(1.0f);
  for (; i + 16 <= m; i += 16) {
    for (int64_t k = 0; k < 16; k += 8) {
      __m256 a = Sleef_expf8_u10(_mm256_sub_ps(zero, _mm256_loadu_ps(x + i + k)));
      _mm256_storeu_ps(x + i + k, _mm256_div_ps(one, _mm256_add_ps(a, one)));
    }
  }
  return i;
}

#else
int64_t sigmoid_avx512(float*, int64_t) { return 0; }
int64_t sigmoid_avx2(float*, int64_t) { return 0; }
#endif

// sigmoid_ of one contiguous row of m floats, as ATen's kernel runs it on one inner loop
void sigmoid_row(float* x, int64_t m) {
  int64_t i = 0;
  switch (capability()) {
    case Cap::kAvx512: i = sigmoid_avx512(x, m); break;
    case Cap::kAvx2: i = sigmoid_avx2(x, m); break;
    default: break;
  }
  for (; i < m; ++i) x[i] = sigmoid_scalar(x[i]);
}

void tanh_row(const float* in, float* out, int64_t m) {
  for (int64_t i = 0; i < m; i += 1 << 30) vmsTanh(static_cast<int>(std::min<int64_t>(m - i, 1 << 30)), in + i, out + i,
                                                    kVmlMode);
}

bool fma_rounding() { return capability() == Cap::kAvx2 || capability() == Cap::kAvx512; }

// c = f c_prev + i g (addcmul's rounding), row r of n: c_prev broadcast when its column stride is 0
#if CELL_X86
__attribute__((target("avx2,fma"))) void cell_state_fma(const float* i_, const float* f_, const float* g_,
                                                        const float* cp, int64_t cp_col, float* c, int64_t n,
                                                        int64_t W) {
  for (int64_t r = 0; r < n; ++r) {
    const int64_t o = r * W;
    const float* cpr = cp + (cp_col ? o : r);
    int64_t j = 0;
    if (cp_col) {
      for (; j + 8 <= W; j += 8) {
        __m256 fc = _mm256_mul_ps(_mm256_loadu_ps(f_ + o + j), _mm256_loadu_ps(cpr + j));
        _mm256_storeu_ps(c + o + j, _mm256_fmadd_ps(_mm256_loadu_ps(i_ + o + j), _mm256_loadu_ps(g_ + o + j), fc));
      }
      for (; j < W; ++j) c[o + j] = std::fma(i_[o + j], g_[o + j], f_[o + j] * cpr[j]);
    } else {
      const __m256 cv = _mm256_set1_ps(cpr[0]);
      for (; j + 8 <= W; j += 8) {
        __m256 fc = _mm256_mul_ps(_mm256_loadu_ps(f_ + o + j), cv);
        _mm256_storeu_ps(c + o + j, _mm256_fmadd_ps(_mm256_loadu_ps(i_ + o + j), _mm256_loadu_ps(g_ + o + j), fc));
      }
      for (; j < W; ++j) c[o + j] = std::fma(i_[o + j], g_[o + j], f_[o + j] * cpr[0]);
    }
  }
}

#else
void cell_state_fma(const float* i_, const float* f_, const float* g_, const float* cp, int64_t cp_col, float* c,
                    int64_t n, int64_t W) {
  for (int64_t r = 0; r < n; ++r)
    for (int64_t j = 0; j < W; ++j) {
      const int64_t o = r * W + j;
      c[o] = std::fma(i_[o], g_[o], f_[o] * cp[cp_col ? o : r]);
    }
}
#endif

void cell_state_plain(const float* i_, const float* f_, const float* g_, const float* cp, int64_t cp_col, float* c,
                      int64_t n, int64_t W) {
  for (int64_t r = 0; r < n; ++r) {
    const int64_t o = r * W;
    for (int64_t j = 0; j < W; ++j) {
      const float fc = f_[o + j] * cp[cp_col ? o + j : r];
      const float ig = i_[o + j] * g_[o + j];
      c[o + j] = fc + ig;
    }
  }
}

#if CELL_X86
__attribute__((target("avx2,fma"))) void mul_avx2(const float* a, const float* b, float* out, int64_t m) {
  int64_t j = 0;
  for (; j + 8 <= m; j += 8) _mm256_storeu_ps(out + j, _mm256_mul_ps(_mm256_loadu_ps(a + j), _mm256_loadu_ps(b + j)));
  for (; j < m; ++j) out[j] = a[j] * b[j];
}

#else
void mul_avx2(const float* a, const float* b, float* out, int64_t m) {
  for (int64_t j = 0; j < m; ++j) out[j] = a[j] * b[j];
}
#endif

void mul_rows(const float* a, const float* b, float* out, int64_t m) {
  if (fma_rounding()) return mul_avx2(a, b, out, m);
  for (int64_t j = 0; j < m; ++j) out[j] = a[j] * b[j];
}

// the backward's elementwise step of one member (m = n W floats per gate), from float j on,
// one FMA rounding in dc + dh o tanh'(c): the vector loop's remainder, and all of it off x86
inline void backward_fma_from(int64_t j, const float* dh, const float* dc, const float* o_dtc, const float* cc,
                              const float* ch, const float* fg, float* d_pre, float* dc_out, int64_t m) {
  for (; j < m; ++j) {
    const float d = std::fma(dh[j], o_dtc[j], dc[j]);
    for (int q = 0; q < 3; ++q) d_pre[q * m + j] = d * cc[q * m + j];
    d_pre[3 * m + j] = dh[j] * ch[j];
    dc_out[j] = d * fg[j];
  }
}

#if CELL_X86
__attribute__((target("avx2,fma"))) void backward_fma(const float* dh, const float* dc, const float* o_dtc,
                                                      const float* cc, const float* ch, const float* fg, float* d_pre,
                                                      float* dc_out, int64_t m) {
  int64_t j = 0;
  for (; j + 8 <= m; j += 8) {
    const __m256 h = _mm256_loadu_ps(dh + j);
    const __m256 d = _mm256_fmadd_ps(h, _mm256_loadu_ps(o_dtc + j), _mm256_loadu_ps(dc + j));
    for (int q = 0; q < 3; ++q) _mm256_storeu_ps(d_pre + q * m + j, _mm256_mul_ps(d, _mm256_loadu_ps(cc + q * m + j)));
    _mm256_storeu_ps(d_pre + 3 * m + j, _mm256_mul_ps(h, _mm256_loadu_ps(ch + j)));
    _mm256_storeu_ps(dc_out + j, _mm256_mul_ps(d, _mm256_loadu_ps(fg + j)));
  }
  backward_fma_from(j, dh, dc, o_dtc, cc, ch, fg, d_pre, dc_out, m);
}

#else
void backward_fma(const float* dh, const float* dc, const float* o_dtc, const float* cc, const float* ch,
                  const float* fg, float* d_pre, float* dc_out, int64_t m) {
  backward_fma_from(0, dh, dc, o_dtc, cc, ch, fg, d_pre, dc_out, m);
}

#endif

void backward_plain(const float* dh, const float* dc, const float* o_dtc, const float* cc, const float* ch,
                    const float* fg, float* d_pre, float* dc_out, int64_t m) {
  for (int64_t j = 0; j < m; ++j) {
    const float p = dh[j] * o_dtc[j];
    const float d = dc[j] + p;
    for (int q = 0; q < 3; ++q) d_pre[q * m + j] = d * cc[q * m + j];
    d_pre[3 * m + j] = dh[j] * ch[j];
    dc_out[j] = d * fg[j];
  }
}

bool kernels_present() {
  if (vmsTanh == nullptr || !at::hasMKL()) return false;
  switch (capability()) {
#if CELL_X86
    case Cap::kAvx512: return Sleef_expf16_u10 != nullptr;
    case Cap::kAvx2: return Sleef_expf8_u10 != nullptr;
#endif
    case Cap::kDefault: return true;
    default: return false;
  }
}

// ATen's calls for one training cell update (fused_rollout.cpp's before these kernels)
std::tuple<Tensor, Tensor, Tensor> aten_forward(const Tensor& pre, const Tensor& c_prev, int64_t n) {
  pre.slice(1, 0, 3 * n).sigmoid_();
  pre.slice(1, 3 * n).tanh_();
  const int64_t E = pre.size(0), W = pre.size(2);
  auto g = pre.view({E, 4, n, W}).unbind(1);
  Tensor c = at::mul(g[1], c_prev).addcmul_(g[0], g[3]);
  Tensor tc = at::tanh(c);
  return {c, tc, at::mul(g[2], tc)};
}

bool self_check() {
  // rows with and without a remainder at every capability's block (B = 7, 64; K = 25 with a
  // broadcast state), values from the saturated to the linear range
  at::NoGradGuard no_grad;
  auto gen = at::make_generator<at::CPUGeneratorImpl>(20261221);
  const int64_t n = 9;
  for (int64_t W : {7, 64}) {
    Tensor pre = at::randn({3, 4 * n, W}, gen, at::kFloat).mul_(4.0), cp = at::randn({3, n, W}, gen, at::kFloat);
    Tensor ref = pre.clone();
    auto [c0, tc0, h0] = aten_forward(ref, cp, n);
    Tensor c = at::empty_like(cp), tc = at::empty_like(cp), h = at::empty_like(cp);
    forward(pre, cp, c, tc, h, n);
    if (!at::equal(pre, ref) || !at::equal(c, c0) || !at::equal(tc, tc0) || !at::equal(h, h0)) return false;
    // backward: step t = 1 of T = 2 stacked steps; forget a view of stacked gates, as in the rollout
    Tensor dh = at::randn({3, n, W}, gen, at::kFloat), dc = at::randn({3, n, W}, gen, at::kFloat);
    Tensor o_dtc = at::randn({2, 3, n, W}, gen, at::kFloat), cc = at::randn({2, 3, 3, n, W}, gen, at::kFloat);
    Tensor ch = at::randn({2, 3, n, W}, gen, at::kFloat);
    Tensor fg = at::rand({2, 3, 4, n, W}, gen, at::kFloat).select(2, 1);
    Tensor dck = at::addcmul(dc, dh, o_dtc.select(0, 1));
    Tensor d_ref = at::empty({3, 4, n, W}, dck.options());
    Tensor d3 = d_ref.slice(1, 0, 3), d1 = d_ref.select(1, 3);
    at::mul_out(d3, dck.unsqueeze(1), cc.select(0, 1));
    at::mul_out(d1, dh, ch.select(0, 1));
    Tensor dc_ref = dck.mul_(fg.select(0, 1));
    auto [d_pre, dc_new] = backward(dh, dc, o_dtc, cc, ch, fg, 1, n);
    if (!at::equal(d_pre, d_ref.view({3, 4 * n, W})) || !at::equal(dc_new, dc_ref)) return false;
  }
  // the MPC's layout: one block of 4n x K, the state n x 1 broadcast, then n x K
  const int64_t K = 25;
  for (int64_t cols : {int64_t{1}, K}) {
    Tensor gates = at::randn({4 * n, K}, gen, at::kFloat).mul_(4.0), cp = at::randn({n, cols}, gen, at::kFloat);
    Tensor ref = gates.clone();
    ref.slice(0, 0, 3 * n).sigmoid_();
    Tensor gg = ref.slice(0, 3 * n).tanh_();
    Tensor c0 = at::mul(ref.slice(0, n, 2 * n), cp).addcmul_(ref.slice(0, 0, n), gg);
    Tensor h0 = at::tanh(c0).mul_(ref.slice(0, 2 * n, 3 * n));
    Tensor c = at::empty({n, K}, gates.options()), h = at::empty({n, K}, gates.options());
    forward_columns(gates, cp, c, h, n);
    if (!at::equal(gates, ref) || !at::equal(c, c0) || !at::equal(h, h0)) return false;
  }
  return true;
}

}  // namespace

bool exact_for(int64_t sigmoid_numel) {
  // ATen splits an elementwise op over threads from GRAIN_SIZE elements on, at places that
  // would move the sigmoid's scalar remainders: the kernels then leave it to ATen
  return (sigmoid_numel < at::internal::GRAIN_SIZE || at::get_num_threads() == 1) && exact();
}

bool exact() {
  static const bool ok = kernels_present() && self_check();
  if (!ok) return false;
  // CUTTING_DYNAMICS_NO_CELL_KERNELS=1: ATen's calls instead (the same bits; to compare speeds)
  const char* off = std::getenv("CUTTING_DYNAMICS_NO_CELL_KERNELS");
  return off == nullptr || *off == '\0' || std::string(off) == "0";
}

void update(float* gates, int64_t g_stride, const float* cp, int64_t cp_stride, int64_t cp_col, float* c,
                 float* tc, float* h, int64_t P, int64_t n, int64_t W) {
  const int64_t m = n * W;
  for (int64_t p = 0; p < P; ++p) {
    float* g = gates + p * g_stride;
    sigmoid_row(g, 3 * m);
    tanh_row(g + 3 * m, g + 3 * m, m);
    float *cb = c + p * m, *tb = tc + p * m, *hb = h + p * m;
    if (fma_rounding()) cell_state_fma(g, g + m, g + 3 * m, cp + p * cp_stride, cp_col, cb, n, W);
    else cell_state_plain(g, g + m, g + 3 * m, cp + p * cp_stride, cp_col, cb, n, W);
    tanh_row(cb, tb, m);
    mul_rows(g + 2 * m, tb, hb, m);
  }
}

void forward(Tensor& pre, const Tensor& c_prev, Tensor& c, Tensor& tc, Tensor& h, int64_t n) {
  const int64_t P = pre.size(0), W = pre.size(2);
  update(pre.data_ptr<float>(), 4 * n * W, c_prev.data_ptr<float>(), n * W, 1, c.data_ptr<float>(),
              tc.data_ptr<float>(), h.data_ptr<float>(), P, n, W);
}

void forward_columns(Tensor& gates, const Tensor& c_prev, Tensor& c, Tensor& h, int64_t n) {
  const int64_t K = gates.size(1);
  update(gates.data_ptr<float>(), 0, c_prev.data_ptr<float>(), 0, c_prev.size(1) == K ? 1 : 0,
              c.data_ptr<float>(), h.data_ptr<float>(), h.data_ptr<float>(), 1, n, K);
}

std::tuple<Tensor, Tensor> backward(const Tensor& dh, const Tensor& dc, const Tensor& o_dtc, const Tensor& coef_c,
                                    const Tensor& coef_h, const Tensor& forget, int64_t t, int64_t n) {
  const int64_t E = dh.size(0), W = dh.size(2), m = n * W;
  TORCH_CHECK(dh.is_contiguous() && dc.is_contiguous() && o_dtc.is_contiguous() && coef_c.is_contiguous() &&
                  coef_h.is_contiguous() && forget.stride(3) == 1 && forget.stride(2) == W,
              "cell::backward: unexpected layout");
  Tensor d_pre = at::empty({E, 4 * n, W}, dh.options()), dc_out = at::empty({E, n, W}, dh.options());
  const float *pdh = dh.data_ptr<float>(), *pdc = dc.data_ptr<float>(), *po = o_dtc.data_ptr<float>() + t * E * m,
              *pcc = coef_c.data_ptr<float>() + t * 3 * E * m, *pch = coef_h.data_ptr<float>() + t * E * m,
              *pf = forget.data_ptr<float>() + t * forget.stride(0);
  float *pd = d_pre.data_ptr<float>(), *pdo = dc_out.data_ptr<float>();
  const int64_t f_stride = forget.stride(1);
  for (int64_t e = 0; e < E; ++e) {
    const int64_t o = e * m;
    if (fma_rounding())
      backward_fma(pdh + o, pdc + o, po + o, pcc + 3 * o, pch + o, pf + e * f_stride, pd + 4 * o, pdo + o, m);
    else
      backward_plain(pdh + o, pdc + o, po + o, pcc + 3 * o, pch + o, pf + e * f_stride, pd + 4 * o, pdo + o, m);
  }
  return {d_pre, dc_out};
}

}  // namespace cell
