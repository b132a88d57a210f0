// The rollout loops in C++ (pipeline/models/native.py): declarations shared by the sources.
#pragma once

#include <torch/extension.h>

#include <memory>
#include <optional>
#include <string>
#include <tuple>
#include <vector>

// x86-64 only: the kernels' AVX intrinsics (lstm_cell.cpp, adam.cpp); elsewhere their
// portable stand-ins compile and the checks against ATen turn the kernels off
#if !defined(CELL_X86)
#if defined(__x86_64__)
#define CELL_X86 1
#else
#define CELL_X86 0
#endif
#endif
#if CELL_X86
#include <immintrin.h>
#endif

// MKL's mkl_vml_defines.h: VML_HA | VML_FTZDAZ_OFF | VML_ERRMODE_IGNORE, the mode ATen calls
// VML's functions in (ATen/cpu/vml.h)
constexpr long long kVmlMode = 0x00000002 | 0x00140000 | 0x00000100;

using at::Tensor;
using TensorList = std::vector<Tensor>;

// What the forward keeps for the backward (Rollout's ctx.lists, ctx.dims, ctx.diff).
struct Saved {
  int64_t E = 0, B = 0, L = 0, M = 0, H = 0, n = 0;
  int64_t ne = 0, layers = 0, nd = 0;
  bool lstm = true;
  bool fast = false;  // the LSTM cells by lstm_cell.cpp's kernels
  TensorList enc_hist;  // the input, then each encoder layer's output (history steps)
  Tensor x_fed;         // the fed-back blocks' first-layer input without their Δp̂
  std::vector<TensorList> enc_fed, cell_in, h_prev, c_prev, acts, tanh_c, dec_io;
  TensorList preds;
  Tensor diff;  // prediction - target (loss mode)
  Tensor dp_cols;
};

// lstm_cell.cpp: the LSTM cell's elementwise update and its backward in one loop each, the
// same bits as ATen's calls where exact() (checked once per process), float32 only.
namespace cell {
bool exact();
// exact() for a cell update whose sigmoid covers sigmoid_numel floats, at this thread count
bool exact_for(int64_t sigmoid_numel);
// the update of P blocks of W columns: gates 4n x W each (rows i, f, o, g; block stride
// g_stride; activated in place), c_prev n x W (column stride cp_col 1) or n x 1 (0), block
// stride cp_stride; c, tc, h P x n x W contiguous (c may be c_prev, tc may be h)
void update(float* gates, int64_t g_stride, const float* c_prev, int64_t cp_stride, int64_t cp_col, float* c,
            float* tc, float* h, int64_t P, int64_t n, int64_t W);
// training: pre E x 4n x B (rows i, f, o, g; activated in place), c_prev E x n x B; c, tc, h
// E x n x B, all contiguous
void forward(Tensor& pre, const Tensor& c_prev, Tensor& c, Tensor& tc, Tensor& h, int64_t n);
// the MPC: gates 4n x K (rows i, f, o, g; activated in place), c_prev n x K or n x 1; c, h n x K
void forward_columns(Tensor& gates, const Tensor& c_prev, Tensor& c, Tensor& h, int64_t n);
// fused_rollout.cpp's backward at step t: (d pre E x 4n x B in nn.LSTM's (i, f, g, o) rows, dc
// of step t - 1) from dh, dc (E x n x B) and step t of o_dtc, coef_h (T x E x n x B), coef_c
// (T x E x 3 x n x B) and forget (T x E x n x B, rows contiguous)
std::tuple<Tensor, Tensor> backward(const Tensor& dh, const Tensor& dc, const Tensor& o_dtc, const Tensor& coef_c,
                                    const Tensor& coef_h, const Tensor& forget, int64_t t, int64_t n);
}  // namespace cell

// small_gemm.cpp: at::bmm(A, B), at::baddbmm(C, A, B) (float32, E x m x k by E x k x n, C
// E x m x n or a bias E x m x 1), at::addmm(C, A, B) and at::addmm_out(out, C, A, B) (out may
// be C: addmm_), the same bits, in one loop where that is checked to hold (else ATen's call).
namespace gemm {
Tensor bmm(const Tensor& A, const Tensor& B);
Tensor baddbmm(const Tensor& C, const Tensor& A, const Tensor& B);
Tensor addmm(const Tensor& C, const Tensor& A, const Tensor& B);
Tensor& addmm_out(Tensor& out, const Tensor& C, const Tensor& A, const Tensor& B);
// whether the loop (not ATen's call) computes that shape here; add: none | full | column
bool runs(int64_t m, int64_t k, int64_t n, const std::string& add, bool batched);
}  // namespace gemm

// fused_rollout.cpp: pipeline.models.fused.Rollout's forward and backward.
std::tuple<Tensor, std::shared_ptr<Saved>> forward(
    int64_t ne, const std::string& cell, int64_t layers, int64_t nd, const Tensor& history,
    const Tensor& future_f_r, const std::optional<Tensor>& prior, const std::optional<Tensor>& target,
    const TensorList& weights, const Tensor& gate_order, const Tensor& dp_cols, int64_t fs_start,
    int64_t fs_stop);
TensorList backward(const std::shared_ptr<Saved>& sp, Tensor grad_preds, const TensorList& weights);

// lstm_fast.cpp: pipeline.models.lstm.LSTMDynamics' inference fast path.
void lstm_wavefront(const Tensor& a, int64_t n_blocks, const TensorList& w_ih, const TensorList& w_hh,
                    const TensorList& b, const Tensor& gates, const Tensor& c, const Tensor& h, int64_t n);
std::tuple<TensorList, TensorList> lstm_fast_steps(
    const std::optional<Tensor>& first, const Tensor& held, const Tensor& w_fb, const TensorList& slots,
    const TensorList& outs, TensorList hs, TensorList cs, int64_t start, int64_t stop, int64_t in_off,
    int64_t out_off, const TensorList& w_ih, const TensorList& w_hh, const TensorList& b,
    const Tensor& gates_all, const TensorList& gates_bias, int64_t n);

// adam.cpp: torch.optim.Adam's foreach update (pipeline/models/optimizer.py) in one loop per parameter.
bool adam_fma_rounding();
bool adam_step(const TensorList& params, const TensorList& grads, const TensorList& exp_avgs,
               const TensorList& exp_avg_sqs, const TensorList& steps, double lr, double beta1, double beta2,
               double weight_decay, double eps);
