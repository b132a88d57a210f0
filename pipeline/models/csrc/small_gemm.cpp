// The rollout loops' small products in one register-blocked loop, without ATen's dispatch,
// MKL's set-up and baddbmm's copy of the added term into the result: in training the bmm /
// baddbmm of a step's E x m x k weights on its E x k x B activations (and the history's
// encoder), in an MPC decision the addmm of the recursive steps.  At the paper's sizes ATen
// takes 4 us for a 3-seed 36 x 9 by 9 x 64 product (~1.3 us of arithmetic at MKL's rate) and
// 19 us for a 90 x 36 by 36 x 64 one (~13 us): the rest is set-up and copies.
//
// The bits are MKL's: at these sizes MKL's sgemm accumulates each output element over k in
// order, one fused multiply-add per term from zero, then adds the beta = 1 term (measured on
// this machine for every shape of the rollouts).  This loop does exactly that.  Because that
// is an observation about one library on one CPU and not a contract, each (m, k, n, added
// term, batched or not, threads) is checked once per process against ATen itself on random
// data; a shape that differs, a non-dense operand, a CPU without AVX-512 or a float64 tensor
// takes ATen's call.
#include "loops.h"

#include <ATen/CPUGeneratorImpl.h>

#include <cstdlib>
#include <map>
#include <mutex>
#include <string>
#include <tuple>

namespace gemm {
namespace {

enum class Add { kNone, kFull, kColumn };  // no added term, E x m x n, E x m x 1 (a bias)

#if CELL_X86
// Rows [i0, i0 + R) and the column vectors [j0, j0 + 16 V) (the last one masked) of one member:
// out = sum_k A[i, k] B[k, j] in k's order (FMA from zero), then + C.
template <int R, int V>
__attribute__((target("avx512f"))) inline void block(const float* A, int64_t lda, const float* B, int64_t ldb,
                                                     int64_t k, const float* C, int64_t ldc, int64_t c_col,
                                                     float* out, int64_t ldo, int64_t j0, __mmask16 last) {
  __m512 acc[R][V];
#pragma GCC unroll 4
  for (int r = 0; r < R; ++r)
#pragma GCC unroll 4
    for (int v = 0; v < V; ++v) acc[r][v] = _mm512_setzero_ps();
  for (int64_t kk = 0; kk < k; ++kk) {
    __m512 b[V];
    const float* brow = B + kk * ldb + j0;
#pragma GCC unroll 4
    for (int v = 0; v < V; ++v)
      b[v] = v == V - 1 ? _mm512_maskz_loadu_ps(last, brow + 16 * v) : _mm512_loadu_ps(brow + 16 * v);
#pragma GCC unroll 4
    for (int r = 0; r < R; ++r) {
      const __m512 a = _mm512_set1_ps(A[r * lda + kk]);
#pragma GCC unroll 4
      for (int v = 0; v < V; ++v) acc[r][v] = _mm512_fmadd_ps(a, b[v], acc[r][v]);
    }
  }
#pragma GCC unroll 4
  for (int r = 0; r < R; ++r)
#pragma GCC unroll 4
    for (int v = 0; v < V; ++v) {
      const __mmask16 mask = v == V - 1 ? last : static_cast<__mmask16>(0xFFFF);
      __m512 x = acc[r][v];
      if (C) {
        const __m512 c = c_col ? _mm512_maskz_loadu_ps(mask, C + r * ldc + j0 + 16 * v) : _mm512_set1_ps(C[r * ldc]);
        x = _mm512_add_ps(x, c);
      }
      _mm512_mask_storeu_ps(out + r * ldo + j0 + 16 * v, mask, x);
    }
}

template <int R>
__attribute__((target("avx512f"))) void rows(const float* A, int64_t lda, const float* B, int64_t ldb, int64_t k,
                                             int64_t n, const float* C, int64_t ldc, int64_t c_col, float* out,
                                             int64_t ldo) {
  int64_t j = 0;
  for (; j + 64 <= n; j += 64) block<R, 4>(A, lda, B, ldb, k, C, ldc, c_col, out, ldo, j, 0xFFFF);
  for (; j < n; j += 16) {
    const int64_t left = n - j;
    const __mmask16 last = left >= 16 ? static_cast<__mmask16>(0xFFFF) : static_cast<__mmask16>((1u << left) - 1);
    block<R, 1>(A, lda, B, ldb, k, C, ldc, c_col, out, ldo, j, last);
  }
}

// one member: out (m x n, row stride ldo) = A (m x k) B (k x n) (+ C)
__attribute__((target("avx512f"))) void member(const float* A, int64_t lda, const float* B, int64_t ldb, int64_t m,
                                               int64_t k, int64_t n, const float* C, int64_t ldc, int64_t c_col,
                                               float* out, int64_t ldo) {
  int64_t i = 0;
  for (; i + 4 <= m; i += 4)
    rows<4>(A + i * lda, lda, B, ldb, k, n, C ? C + i * ldc : nullptr, ldc, c_col, out + i * ldo, ldo);
  for (; i < m; ++i)
    rows<1>(A + i * lda, lda, B, ldb, k, n, C ? C + i * ldc : nullptr, ldc, c_col, out + i * ldo, ldo);
}

bool avx512() { return __builtin_cpu_supports("avx512f"); }
#else
void member(const float*, int64_t, const float*, int64_t, int64_t, int64_t, int64_t, const float*, int64_t, int64_t,
            float*, int64_t) {}
bool avx512() { return false; }
#endif


// the loop over E members (stride se_* between them, E = 1 for a matrix): out = A B (+ C);
// out may be C itself (an in-place addmm_: each element's C is read before it is written)
void run_into(int64_t E, const Tensor& A, int64_t sea, const Tensor& B, int64_t seb, const Tensor* C, int64_t sec,
              float* po, int64_t seo, int64_t ldo) {
  const int64_t m = A.size(-2), k = A.size(-1), n = B.size(-1);
  const float *pa = A.data_ptr<float>(), *pb = B.data_ptr<float>(), *pc = C ? C->data_ptr<float>() : nullptr;
  const int64_t c_col = C && C->size(-1) != 1 ? 1 : 0, ldc = C ? (C->size(-2) == 1 ? 0 : C->stride(-2)) : 0;
  for (int64_t e = 0; e < E; ++e)
    member(pa + e * sea, k, pb + e * seb, n, m, k, n, pc ? pc + e * sec : nullptr, ldc, c_col, po + e * seo, ldo);
}

Tensor run(const Tensor& A, const Tensor& B, const Tensor* C) {
  const int64_t E = A.size(0), m = A.size(1), n = B.size(2);
  Tensor out = at::empty({E, m, n}, A.options());
  run_into(E, A, A.stride(0), B, B.stride(0), C, C ? C->stride(0) : 0, out.data_ptr<float>(), m * n, n);
  return out;
}

// each matrix dense and row-major (the layout the check runs on)
bool dense(const Tensor& t) {
  const int64_t d = t.dim();
  return (t.size(d - 1) == 1 || t.stride(d - 1) == 1) && (t.size(d - 2) == 1 || t.stride(d - 2) == t.size(d - 1));
}

// an added term: the result's shape, or a bias column (m x 1)
bool addable(const Tensor& C, int64_t m, int64_t n) {
  const int64_t d = C.dim();
  return C.scalar_type() == at::kFloat && C.size(d - 2) == m && (C.size(d - 1) == n || C.size(d - 1) == 1) &&
         (C.size(d - 1) == 1 || dense(C));
}

// whether the loop gives ATen's bits for this shape here (checked once per shape, call and
// thread count): against at::baddbmm / at::bmm (batched) or at::addmm (matrices)
bool exact(int64_t m, int64_t k, int64_t n, Add add, bool batched) {
  static std::mutex mu;
  static std::map<std::tuple<int64_t, int64_t, int64_t, int, bool, int>, bool> known;
  const auto key = std::make_tuple(m, k, n, static_cast<int>(add), batched, at::get_num_threads());
  std::lock_guard<std::mutex> hold(mu);
  auto it = known.find(key);
  if (it != known.end()) return it->second;
  if (!batched && add == Add::kNone) return false;  // the matrix products here are all addmm: no at::mm to match
  auto gen = at::make_generator<at::CPUGeneratorImpl>(20261221);  // not the global generator: training's draws stay
  bool same = true;
  for (int trial = 0; trial < 2 && same; ++trial) {
    Tensor A = at::randn({2, m, k}, gen, at::kFloat), B = at::randn({2, k, n}, gen, at::kFloat);
    Tensor C = add == Add::kNone ? Tensor() : at::randn({2, m, add == Add::kColumn ? 1 : n}, gen, at::kFloat);
    const Tensor* pc = C.defined() ? &C : nullptr;
    if (batched) {
      same = at::equal(run(A, B, pc), pc ? at::baddbmm(C, A, B) : at::bmm(A, B));
    } else {
      for (int64_t e = 0; e < 2 && same; ++e) {
        Tensor a = A[e], b = B[e], out = at::empty({m, n}, A.options());
        Tensor c = C[e];
        run_into(1, a, 0, b, 0, &c, 0, out.data_ptr<float>(), 0, n);
        same = at::equal(out, at::addmm(c, a, b));
      }
    }
  }
  known.emplace(key, same);
  return same;
}

bool enabled() {
  // CUTTING_DYNAMICS_NO_SMALL_GEMM=1: ATen's calls instead (the same bits; to compare speeds)
  const char* off = std::getenv("CUTTING_DYNAMICS_NO_SMALL_GEMM");
  static const bool cpu = avx512();
  return cpu && !(off && *off && std::string(off) != "0");
}

Add kind_of(const Tensor* C) { return !C ? Add::kNone : (C->size(-1) == 1 ? Add::kColumn : Add::kFull); }

Tensor product(const Tensor& A, const Tensor& B, const Tensor* C) {
  const bool ok = A.scalar_type() == at::kFloat && B.scalar_type() == at::kFloat && A.dim() == 3 && B.dim() == 3 &&
                  A.size(0) == B.size(0) && A.size(2) == B.size(1) && dense(A) && dense(B) &&
                  (!C || (C->dim() == 3 && C->size(0) == A.size(0) && addable(*C, A.size(1), B.size(2)))) &&
                  B.size(2) > 1 && enabled();
  if (!ok || !exact(A.size(1), A.size(2), B.size(2), kind_of(C), true))
    return C ? at::baddbmm(*C, A, B) : at::bmm(A, B);
  return run(A, B, C);
}

}  // namespace

Tensor bmm(const Tensor& A, const Tensor& B) { return product(A, B, nullptr); }

Tensor baddbmm(const Tensor& C, const Tensor& A, const Tensor& B) { return product(A, B, &C); }

Tensor& addmm_out(Tensor& out, const Tensor& C, const Tensor& A, const Tensor& B) {
  const int64_t m = A.size(0), n = B.size(1);
  const bool ok = A.scalar_type() == at::kFloat && B.scalar_type() == at::kFloat && A.dim() == 2 && B.dim() == 2 &&
                  A.size(1) == B.size(0) && dense(A) && dense(B) && C.dim() == 2 && addable(C, m, n) &&
                  out.scalar_type() == at::kFloat && out.dim() == 2 && out.size(0) == m && out.size(1) == n &&
                  dense(out) && (out.is_same(C) || !out.is_alias_of(C)) && !out.is_alias_of(A) &&
                  !out.is_alias_of(B) && n > 1 && enabled();
  if (!ok || !exact(m, A.size(1), n, kind_of(&C), false)) return at::addmm_out(out, C, A, B);
  run_into(1, A, 0, B, 0, &C, 0, out.data_ptr<float>(), 0, out.size(0) == 1 ? n : out.stride(0));
  return out;
}

bool runs(int64_t m, int64_t k, int64_t n, const std::string& add, bool batched) {
  TORCH_CHECK(add == "none" || add == "full" || add == "column", "small_gemm_runs: add must be none | full | column");
  const Add kind = add == "none" ? Add::kNone : (add == "full" ? Add::kFull : Add::kColumn);
  return n > 1 && enabled() && exact(m, k, n, kind, batched);
}

Tensor addmm(const Tensor& C, const Tensor& A, const Tensor& B) {
  Tensor out = at::empty({A.size(0), B.size(1)}, A.options());
  return gemm::addmm_out(out, C, A, B);
}

}  // namespace gemm
