// The loops of pipeline/models/fused.py's Rollout (forward and hand-written backward) in C++:
// the training step (pipeline/models/native.py).
//
// Why: at the paper's sizes a training step is bound by the number of tensor operations,
// and each one called from Python costs its interpreter and binding overhead on top of
// ATen's.  These functions make the same ATen calls, in the same order and with the same
// arguments, as Rollout.forward / Rollout.backward, except the LSTM cells' elementwise
// updates, which lstm_cell.cpp does in one loop each with ATen's rounding, and the products of
// the history and of each step (gemm::), which small_gemm.cpp computes in MKL's order where
// that is checked to hold: the results are the same bits (tests/test_native.py).  The weight
// gradients' products (k = the steps' windows) are MKL's, which blocks those sums its own way.
// Any change here must be mirrored in fused.py, which stays the reference (and the path used
// where no C++ compiler is available).
#include "loops.h"

namespace {

Tensor one_minus_sq(const Tensor& x) {  // 1 - x²: tanh's derivative from its output
  return at::addcmul(at::ones_like(x), x, x, -1.0);
}

Tensor tr(const Tensor& w) { return w.transpose(1, 2); }

}  // namespace

// Rollout.forward: returns (predictions E x H x 3M x B, or each member's MSE with a target; Saved).
std::tuple<Tensor, std::shared_ptr<Saved>> forward(
    int64_t ne, const std::string& cell, int64_t layers, int64_t nd, const Tensor& history,
    const Tensor& future_f_r, const std::optional<Tensor>& prior, const std::optional<Tensor>& target,
    const TensorList& weights, const Tensor& gate_order, const Tensor& dp_cols, int64_t fs_start,
    int64_t fs_stop) {
  at::NoGradGuard no_grad;
  auto s = std::make_shared<Saved>();
  const int64_t E = history.size(0), B = history.size(1), L = history.size(2), M = history.size(3);
  const int64_t H = future_f_r.size(2);
  const int64_t T = L + H - 1;
  const bool lstm = cell == "lstm";
  std::vector<std::pair<Tensor, Tensor>> enc, dec;
  for (int64_t i = 0; i < ne; ++i) enc.emplace_back(weights[2 * i], weights[2 * i + 1].unsqueeze(2));
  for (int64_t i = 0; i < nd; ++i)
    dec.emplace_back(weights[2 * ne + 4 * layers + 2 * i], weights[2 * ne + 4 * layers + 2 * i + 1].unsqueeze(2));
  const int64_t n = weights[2 * ne + 1].size(-1);
  const bool fast = lstm && history.scalar_type() == at::kFloat && cell::exact_for(E * 3 * n * B);
  TensorList w_ih, w_hh, bias;
  for (int64_t k = 0; k < layers; ++k) {
    const Tensor* c = &weights[2 * ne + 4 * k];
    w_ih.push_back(c[0].index({at::indexing::Slice(), gate_order}));
    w_hh.push_back(c[1].index({at::indexing::Slice(), gate_order}));
    bias.push_back((c[2] + c[3]).index({at::indexing::Slice(), gate_order}).unsqueeze(2));
  }
  Tensor w_dp = enc[0].first.index({at::indexing::Slice(), at::indexing::Slice(), dp_cols});

  // the history's encoder, all L blocks at once (columns t*B + b)
  Tensor x_hist = history.reshape({E, B, L, 9 * M}).permute({0, 3, 2, 1}).reshape({E, 9 * M, L * B});
  s->enc_hist.push_back(x_hist);
  for (auto& wb : enc) s->enc_hist.push_back(at::tanh(gemm::baddbmm(wb.second, wb.first, s->enc_hist.back())));
  Tensor gx0 = gemm::baddbmm(bias[0], w_ih[0], s->enc_hist.back()).view({E, -1, L, B}).permute({2, 0, 1, 3}).contiguous();
  Tensor c_fed;
  if (H > 1) {
    Tensor f_r = future_f_r.slice(2, 0, H - 1).permute({0, 2, 3, 4, 1});  // E x (H-1) x M x 3 x B
    Tensor f_s = history.select(2, -1).slice(3, fs_start, fs_stop).permute({0, 2, 3, 1}).unsqueeze(1).expand_as(f_r);
    Tensor x_fed = at::cat({at::zeros_like(f_r), f_s, f_r}, 3);  // E x (H-1) x M x 9 x B
    x_fed = x_fed.reshape({E, H - 1, 9 * M, B}).permute({0, 2, 1, 3}).reshape({E, 9 * M, (H - 1) * B});
    c_fed = gemm::baddbmm(enc[0].second, enc[0].first, x_fed).view({E, -1, H - 1, B}).permute({2, 0, 1, 3}).contiguous();
    s->x_fed = x_fed;
  }

  TensorList hs, cs;
  for (int64_t k = 0; k < layers; ++k) hs.push_back(history.new_zeros({E, n, B}));
  if (lstm)
    for (int64_t k = 0; k < layers; ++k) cs.push_back(history.new_zeros({E, n, B}));
  s->enc_fed.resize(ne);
  s->cell_in.resize(layers);
  s->h_prev.resize(layers);
  s->c_prev.resize(layers);
  s->acts.resize(layers);
  s->tanh_c.resize(layers);
  s->dec_io.resize(nd + 1);
  TensorList& preds = s->preds;
  for (int64_t t = 0; t < T; ++t) {
    Tensor inp;
    if (t >= L) {
      const int64_t j = t - L;
      Tensor a = at::tanh(gemm::baddbmm(c_fed.select(0, j), w_dp, preds.back()));
      s->enc_fed[0].push_back(a);
      for (int64_t i = 1; i < ne; ++i) {
        a = at::tanh(gemm::baddbmm(enc[i].second, enc[i].first, a));
        s->enc_fed[i].push_back(a);
      }
      inp = a;
    }
    for (int64_t k = 0; k < layers; ++k) {
      s->h_prev[k].push_back(hs[k]);
      Tensor pre;
      if (k == 0 && t < L) {
        pre = gemm::baddbmm(gx0.select(0, t), w_hh[0], hs[0]);
      } else {
        if (k > 0) s->cell_in[k].push_back(inp);
        pre = gemm::baddbmm(gemm::baddbmm(bias[k], w_ih[k], inp), w_hh[k], hs[k]);
      }
      if (lstm && fast) {  // the same bits in one loop (lstm_cell.cpp)
        s->c_prev[k].push_back(cs[k]);
        Tensor c = at::empty_like(cs[k]), tc = at::empty_like(cs[k]), h = at::empty_like(cs[k]);
        cell::forward(pre, cs[k], c, tc, h, n);
        s->tanh_c[k].push_back(tc);
        hs[k] = h;
        cs[k] = c;
      } else if (lstm) {
        s->c_prev[k].push_back(cs[k]);
        pre.slice(1, 0, 3 * n).sigmoid_();
        pre.slice(1, 3 * n).tanh_();
        auto g = pre.view({E, 4, n, B}).unbind(1);  // i, f, o, g
        Tensor c = at::mul(g[1], cs[k]).addcmul_(g[0], g[3]);
        Tensor tc = at::tanh(c);
        s->tanh_c[k].push_back(tc);
        hs[k] = at::mul(g[2], tc);
        cs[k] = c;
      } else {
        hs[k] = pre.tanh_();
      }
      s->acts[k].push_back(pre);
      inp = hs[k];
    }
    if (t >= L - 1) {
      Tensor u = inp;
      s->dec_io[0].push_back(u);
      for (int64_t i = 0; i < nd; ++i) {
        u = gemm::baddbmm(dec[i].second, dec[i].first, u);
        if (i < nd - 1) u = u.tanh_();
        s->dec_io[i + 1].push_back(u);
      }
      if (prior.has_value()) u = u + prior->select(1, t - L + 1);
      preds.push_back(u);
    }
  }
  s->E = E; s->B = B; s->L = L; s->M = M; s->H = H; s->n = n;
  s->ne = ne; s->layers = layers; s->nd = nd; s->lstm = lstm; s->fast = fast;
  s->dp_cols = dp_cols;
  Tensor out = at::stack(preds, 1);  // E x H x 3M x B
  if (!target.has_value()) return {out, s};
  s->diff = out.sub_(*target);
  return {s->diff.square().mean({1, 2, 3}), s};
}

// Rollout.backward: the gradients of the weights, in Rollout's order.
TensorList backward(const std::shared_ptr<Saved>& sp, Tensor grad_preds, const TensorList& weights) {
  at::NoGradGuard no_grad;
  Saved& s = *sp;
  const int64_t E = s.E, B = s.B, L = s.L, M = s.M, H = s.H, n = s.n;
  const int64_t ne = s.ne, layers = s.layers, nd = s.nd;
  const bool lstm = s.lstm;
  const int64_t T = L + H - 1;
  if (s.diff.defined()) {  // d mean(diff²) / d pred = 2 diff / N, per member
    grad_preds = s.diff.mul_(grad_preds.view({E, 1, 1, 1}) * (2.0 / static_cast<double>(s.diff[0].numel())));
    s.diff = Tensor();
  }
  TensorList enc_w_t, w_ih_t, w_hh_t, dec_w_t;
  for (int64_t i = 0; i < ne; ++i) enc_w_t.push_back(tr(weights[2 * i]).contiguous());
  for (int64_t k = 0; k < layers; ++k) {
    w_ih_t.push_back(tr(weights[2 * ne + 4 * k]).contiguous());
    w_hh_t.push_back(tr(weights[2 * ne + 4 * k + 1]).contiguous());
  }
  for (int64_t i = 0; i < nd; ++i) dec_w_t.push_back(tr(weights[2 * ne + 4 * layers + 2 * i]).contiguous());
  Tensor w_dp_t = tr(weights[0].index({at::indexing::Slice(), at::indexing::Slice(), s.dp_cols})).contiguous();
  grad_preds = grad_preds.contiguous();

  TensorList coef_c, coef_h, o_dtc, forget, dtanh;
  for (int64_t k = 0; k < layers; ++k) {
    Tensor a = at::stack(s.acts[k]);
    if (lstm) {
      auto g = a.view({T, E, 4, n, B}).unbind(2);  // i, f, o, g
      Tensor tc = at::stack(s.tanh_c[k]);
      Tensor sg = a.slice(2, 0, 3 * n);
      Tensor ds = at::addcmul(sg, sg, sg, -1.0).view({T, E, 3, n, B});  // σ' = s - s²
      coef_c.push_back(at::stack({g[3] * ds.select(2, 0), at::stack(s.c_prev[k]) * ds.select(2, 1),
                                  g[0] * one_minus_sq(g[3])}, 2));
      coef_h.push_back(tc * ds.select(2, 2));
      o_dtc.push_back(g[2] * one_minus_sq(tc));
      forget.push_back(g[1]);
    } else {
      dtanh.push_back(one_minus_sq(a));
    }
  }
  TensorList enc_fed_d, dec_d;
  if (H > 1)
    for (int64_t i = 0; i < ne; ++i) enc_fed_d.push_back(one_minus_sq(at::stack(s.enc_fed[i])));
  for (int64_t i = 0; i < nd - 1; ++i) dec_d.push_back(one_minus_sq(at::stack(s.dec_io[i + 1])));

  TensorList dh, dc;
  for (int64_t k = 0; k < layers; ++k) dh.push_back(grad_preds.new_zeros({E, n, B}));
  for (int64_t k = 0; k < layers; ++k) dc.push_back(grad_preds.new_zeros({E, n, B}));
  Tensor d_fb;  // what reaches a prediction through the next block's input
  std::vector<TensorList> d_dec(nd, TensorList(H)), d_cell(layers, TensorList(T)),
      d_enc_fed(ne, TensorList(H > 1 ? H - 1 : 0));
  const int64_t top = layers - 1;
  for (int64_t t = T - 1; t >= 0; --t) {
    if (t >= L - 1) {
      const int64_t h_idx = t - L + 1;
      Tensor d = d_fb.defined() ? grad_preds.select(1, h_idx) + d_fb : grad_preds.select(1, h_idx);
      for (int64_t i = nd - 1; i >= 0; --i) {
        if (i < nd - 1) d = d * dec_d[i].select(0, h_idx);
        d_dec[i][h_idx] = d;
        d = gemm::bmm(dec_w_t[i], d);
      }
      dh[top] = dh[top] + d;
    }
    for (int64_t k = layers - 1; k >= 0; --k) {
      Tensor d_pre;
      if (lstm && s.fast) {  // the same bits in one loop (lstm_cell.cpp)
        std::tie(d_pre, dc[k]) = cell::backward(dh[k], dc[k], o_dtc[k], coef_c[k], coef_h[k], forget[k], t, n);
      } else if (lstm) {
        Tensor dck = at::addcmul(dc[k], dh[k], o_dtc[k].select(0, t));
        d_pre = at::empty({E, 4, n, B}, dck.options());
        Tensor d3 = d_pre.slice(1, 0, 3);
        at::mul_out(d3, dck.unsqueeze(1), coef_c[k].select(0, t));
        Tensor d1 = d_pre.select(1, 3);
        at::mul_out(d1, dh[k], coef_h[k].select(0, t));
        d_pre = d_pre.view({E, 4 * n, B});
        dc[k] = dck.mul_(forget[k].select(0, t));
      } else {
        d_pre = dh[k] * dtanh[k].select(0, t);
      }
      d_cell[k][t] = d_pre;
      dh[k] = gemm::bmm(w_hh_t[k], d_pre);
      if (k > 0) dh[k - 1] = gemm::baddbmm(dh[k - 1], w_ih_t[k], d_pre);
    }
    d_fb = Tensor();
    if (t >= L) {  // back through the fed-back block's encoder to the previous prediction
      const int64_t j = t - L;
      Tensor d = gemm::bmm(w_ih_t[0], d_cell[0][t]);
      for (int64_t i = ne - 1; i >= 0; --i) {
        d = d.mul_(enc_fed_d[i].select(0, j));
        d_enc_fed[i][j] = d;
        d = gemm::bmm(i ? enc_w_t[i] : w_dp_t, d);
      }
      d_fb = d;
    }
  }

  TensorList grads;
  // encoder: the history's L steps at once, then the fed-back steps' gradients
  Tensor d = gemm::bmm(w_ih_t[0], at::cat(TensorList(d_cell[0].begin(), d_cell[0].begin() + L), 2));
  TensorList d_enc_hist(ne);
  for (int64_t i = ne - 1; i >= 0; --i) {
    d = d.mul_(one_minus_sq(s.enc_hist[i + 1]));
    d_enc_hist[i] = d;
    if (i) d = gemm::bmm(enc_w_t[i], d);
  }
  Tensor x_fed;
  if (H > 1) {
    // the fed-back blocks' full first-layer input: their Δp̂ rows are the previous predictions
    x_fed = s.x_fed.view({E, M, 9, (H - 1) * B}).clone();
    x_fed.slice(2, 0, 3).copy_(at::cat(TensorList(s.preds.begin(), s.preds.end() - 1), 2).view({E, M, 3, (H - 1) * B}));
    x_fed = x_fed.view({E, 9 * M, (H - 1) * B});
  }
  for (int64_t i = 0; i < ne; ++i) {
    TensorList parts{d_enc_hist[i]};
    parts.insert(parts.end(), d_enc_fed[i].begin(), d_enc_fed[i].end());
    Tensor d_all = at::cat(parts, 2);
    TensorList ins{s.enc_hist[i]};
    if (H > 1) {
      if (i == 0) ins.push_back(x_fed);
      else ins.insert(ins.end(), s.enc_fed[i - 1].begin(), s.enc_fed[i - 1].end());
    }
    grads.push_back(at::bmm(d_all, tr(at::cat(ins, 2))));
    grads.push_back(d_all.sum(2));
  }
  for (int64_t k = 0; k < layers; ++k) {
    Tensor d_all = at::cat(d_cell[k], 2);  // E x rows x TB
    Tensor in_all;
    if (k == 0) {
      if (H > 1) {
        TensorList ins{s.enc_hist.back()};
        ins.insert(ins.end(), s.enc_fed[ne - 1].begin(), s.enc_fed[ne - 1].end());
        in_all = at::cat(ins, 2);
      } else {
        in_all = s.enc_hist.back();
      }
    } else {
      in_all = at::cat(s.cell_in[k], 2);
    }
    Tensor g_b = d_all.sum(2);
    grads.push_back(at::bmm(d_all, tr(in_all)));
    grads.push_back(at::bmm(d_all, tr(at::cat(s.h_prev[k], 2))));
    grads.push_back(g_b);
    grads.push_back(g_b.clone());
  }
  for (int64_t i = 0; i < nd; ++i) {
    Tensor d_all = at::cat(d_dec[i], 2);  // E x out x HB
    grads.push_back(at::bmm(d_all, tr(at::cat(s.dec_io[i], 2))));
    grads.push_back(d_all.sum(2));
  }
  return grads;
}
