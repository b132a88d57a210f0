// The rollout loops in C++ (pipeline/models/native.py): declarations shared by the sources.
#pragma once

#include <torch/extension.h>

#include <memory>
#include <optional>
#include <string>
#include <tuple>
#include <vector>

using at::Tensor;
using TensorList = std::vector<Tensor>;

// What the forward keeps for the backward (Rollout's ctx.lists, ctx.dims, ctx.diff).
struct Saved {
  int64_t E = 0, B = 0, L = 0, M = 0, H = 0, n = 0;
  int64_t ne = 0, layers = 0, nd = 0;
  bool lstm = true;
  TensorList enc_hist;  // the input, then each encoder layer's output (history steps)
  Tensor x_fed;         // the fed-back blocks' first-layer input without their Δp̂
  std::vector<TensorList> enc_fed, cell_in, h_prev, c_prev, acts, tanh_c, dec_io;
  TensorList preds;
  Tensor diff;  // prediction - target (loss mode)
  Tensor dp_cols;
};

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
