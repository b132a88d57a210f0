// Adam's update (torch.optim.Adam with foreach=True on CPU: pipeline/models/optimizer.py) in
// one loop per parameter instead of ~10 ATen calls per parameter and torch's per-step Python
// bookkeeping: at the paper's sizes the optimizer step is about a fifth of a training epoch,
// almost all of it call overhead (pipeline.bench train).
//
// The loop reproduces, element by element, what torch's _multi_tensor_adam computes (its
// foreach calls fall back to one ATen kernel per tensor on CPU), float32 only:
//   g  = g + wd p                  add with alpha: vec::fmadd(p, wd, g)
//   m  = m + (1 - b1) (g - m)      lerp with a weight < 0.5 (fmadd; else g - (g - m) b1)
//   v  = v b2;  v = v + ((1 - b2) g) g                       mul_, addcmul_
//   p  = p + (s m) / (sqrt(v) / sqrt(bc2) + eps)             sqrt, div_, add_, addcdiv_
// where sqrt is ATen's: MKL VML's vmsSqrt in ATen's mode where torch has MKL (not always the
// correctly rounded square root), else the IEEE one; with the scalars (step, bias corrections, s = -lr / bc1) computed as torch's Python does, in
// double, and rounded to float where ATen takes them.  ATen's AVX2 and AVX512 kernels have one
// rounding in each fmadd / a + b c (FMA), its DEFAULT kernels two: fma_rounding() says which.
// The file is compiled with -ffp-contract=off, so each rounding is written out.  Whether this
// gives torch's bits here is checked once per process against torch.optim.Adam itself
// (optimizer.py); where it does not, torch's step runs.
#include "loops.h"

#include <cmath>
#include <string>
#include <vector>

extern "C" {
// from libtorch_cpu (MKL VML, as ATen's sqrt calls it); weak: absent in a torch without MKL
void vmsSqrt(int n, const float* a, float* r, long long mode) __attribute__((weak));
}

namespace {

struct Scalars {
  float wd, w, b2, val, bc2s, eps, ss;
  bool decay, small;  // wd != 0; the lerp weight < 0.5
};

// one element's moments, then its parameter from den = sqrt(v) (kFma: one rounding per
// fmadd / addcmul)
template <bool kFma>
inline void moments(float p, float g, float& m, float& v, const Scalars& s) {
  if (s.decay) g = kFma ? std::fma(p, s.wd, g) : p * s.wd + g;
  const float d = g - m;
  if (s.small)
    m = kFma ? std::fma(s.w, d, m) : s.w * d + m;
  else
    m = kFma ? std::fma(s.w - 1.0f, d, g) : (s.w - 1.0f) * d + g;
  v = v * s.b2;
  const float vg = s.val * g;
  v = kFma ? std::fma(vg, g, v) : vg * g + v;
}

inline void param(float& p, float m, float root, const Scalars& s) { p = p + (s.ss * m) / (root / s.bc2s + s.eps); }

template <bool kFma>
void moments_scalar(const float* p, const float* g, float* m, float* v, int64_t i, int64_t n, const Scalars& s) {
  for (; i < n; ++i) moments<kFma>(p[i], g[i], m[i], v[i], s);
}

#if CELL_X86
// 8 floats at a time, the same operations (elementwise: the vector width changes no bit)
__attribute__((target("avx2,fma"))) void moments_fma(const float* p, const float* g, float* m, float* v, int64_t n,
                                                     const Scalars& s) {
  const __m256 wd = _mm256_set1_ps(s.wd), w = _mm256_set1_ps(s.small ? s.w : s.w - 1.0f),
               b2 = _mm256_set1_ps(s.b2), val = _mm256_set1_ps(s.val);
  int64_t i = 0;
  for (; i + 8 <= n; i += 8) {
    __m256 gi = _mm256_loadu_ps(g + i), mi = _mm256_loadu_ps(m + i), vi = _mm256_loadu_ps(v + i);
    if (s.decay) gi = _mm256_fmadd_ps(_mm256_loadu_ps(p + i), wd, gi);
    const __m256 d = _mm256_sub_ps(gi, mi);
    mi = _mm256_fmadd_ps(w, d, s.small ? mi : gi);
    vi = _mm256_mul_ps(vi, b2);
    vi = _mm256_fmadd_ps(_mm256_mul_ps(val, gi), gi, vi);
    _mm256_storeu_ps(m + i, mi);
    _mm256_storeu_ps(v + i, vi);
  }
  moments_scalar<true>(p, g, m, v, i, n, s);
}

__attribute__((target("avx2"))) void params_vec(float* p, const float* m, const float* root, int64_t n,
                                                const Scalars& s) {
  const __m256 bc2s = _mm256_set1_ps(s.bc2s), eps = _mm256_set1_ps(s.eps), ss = _mm256_set1_ps(s.ss);
  int64_t i = 0;
  for (; i + 8 <= n; i += 8) {
    const __m256 den = _mm256_add_ps(_mm256_div_ps(_mm256_loadu_ps(root + i), bc2s), eps);
    const __m256 step = _mm256_div_ps(_mm256_mul_ps(ss, _mm256_loadu_ps(m + i)), den);
    _mm256_storeu_ps(p + i, _mm256_add_ps(_mm256_loadu_ps(p + i), step));
  }
  for (; i < n; ++i) param(p[i], m[i], root[i], s);
}
#else
void moments_fma(const float* p, const float* g, float* m, float* v, int64_t n, const Scalars& s) {
  moments_scalar<true>(p, g, m, v, 0, n, s);
}
void params_vec(float* p, const float* m, const float* root, int64_t n, const Scalars& s) {
  for (int64_t i = 0; i < n; ++i) param(p[i], m[i], root[i], s);
}
#endif

// ATen's sqrt of n floats
void sqrt_row(const float* v, float* out, int64_t n) {
  if (vmsSqrt) {
    for (int64_t i = 0; i < n; i += 1 << 30)
      vmsSqrt(static_cast<int>(std::min<int64_t>(n - i, 1 << 30)), v + i, out + i, kVmlMode);
  } else {
    for (int64_t i = 0; i < n; ++i) out[i] = std::sqrt(v[i]);
  }
}

}  // namespace

// ATen's kernels round fmadd once (AVX2, AVX512) or twice (DEFAULT); false elsewhere (the
// check in optimizer.py then decides)
bool adam_fma_rounding() {
  const std::string c = at::get_cpu_capability();
  return CELL_X86 && (c == "AVX2" || c == "AVX512");
}

// One Adam step over parameters with gradients: steps (0-dim float32) += 1, then each
// parameter's update.  Returns false, having written nothing, unless every tensor is float32,
// dense, contiguous and on the CPU, and the sizes match (then torch's step is the caller's).
bool adam_step(const TensorList& params, const TensorList& grads, const TensorList& exp_avgs,
               const TensorList& exp_avg_sqs, const TensorList& steps, double lr, double beta1, double beta2,
               double weight_decay, double eps) {
  const size_t n = params.size();
  if (grads.size() != n || exp_avgs.size() != n || exp_avg_sqs.size() != n || steps.size() != n) return false;
  for (size_t i = 0; i < n; ++i) {
    for (const Tensor* t : {&params[i], &grads[i], &exp_avgs[i], &exp_avg_sqs[i], &steps[i]})
      if (t->layout() != at::kStrided || !t->device().is_cpu() || t->scalar_type() != at::kFloat ||
          !t->is_contiguous())
        return false;
    const int64_t len = params[i].numel();
    if (grads[i].numel() != len || exp_avgs[i].numel() != len || exp_avg_sqs[i].numel() != len ||
        steps[i].numel() != 1)
      return false;
  }
  const bool fma = adam_fma_rounding();
  thread_local std::vector<float> root;  // sqrt(v) of one parameter
  for (size_t i = 0; i < n; ++i) {
    float* step = steps[i].data_ptr<float>();
    *step = *step + 1.0f;  // torch._foreach_add_(steps, 1.0)
    const double t = static_cast<double>(*step);
    // torch's Python: bc = 1 - beta ** step; step_size = (lr / bc1) * -1; bc2 ** 0.5
    const double bc1 = 1.0 - std::pow(beta1, t), bc2 = 1.0 - std::pow(beta2, t);
    Scalars s;
    s.decay = weight_decay != 0.0;
    s.wd = static_cast<float>(weight_decay);
    s.w = static_cast<float>(1.0 - beta1);
    s.small = std::abs(s.w) < 0.5f;
    s.b2 = static_cast<float>(beta2);
    s.val = static_cast<float>(1.0 - beta2);
    s.bc2s = static_cast<float>(std::pow(bc2, 0.5));
    s.eps = static_cast<float>(eps);
    s.ss = static_cast<float>((lr / bc1) * -1.0);
    float* p = params[i].data_ptr<float>();
    float* m = exp_avgs[i].data_ptr<float>();
    float* v = exp_avg_sqs[i].data_ptr<float>();
    const float* g = grads[i].data_ptr<float>();
    const int64_t len = params[i].numel();
    if (fma)
      moments_fma(p, g, m, v, len, s);
    else
      moments_scalar<false>(p, g, m, v, 0, len, s);
    root.resize(static_cast<size_t>(len));
    sqrt_row(v, root.data(), len);
    if (fma)  // an AVX2 CPU (no FMA in this part: any width gives the same bits)
      params_vec(p, m, root.data(), len, s);
    else
      for (int64_t k = 0; k < len; ++k) param(p[k], m[k], root[k], s);
    // in-place ATen calls bump the version counters; the rollout's cached inference weights
    // (pipeline.models.rollout) are keyed by them
    for (const Tensor* x : {&params[i], &exp_avgs[i], &exp_avg_sqs[i], &steps[i]})
      x->unsafeGetTensorImpl()->bump_version();
  }
  return true;
}
