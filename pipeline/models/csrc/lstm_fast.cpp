// The LSTM's inference fast path in C++ (pipeline/models/lstm.py: LSTMDynamics._wavefront
// and LSTMDynamics.fast_steps): the MPC encodes its history and rolls its candidates out
// with these at every decision.  The same ATen calls in the same order as the Python
// methods, on the same buffers, or lstm_cell.cpp's kernels for the cell updates and
// small_gemm.cpp's loop for the recursive steps' products: the same bits
// (tests/test_native.py).  Any change here
// must be mirrored in lstm.py, which stays the reference and the fallback.
#include "loops.h"

// _wavefront: one history (a: D x n_blocks, batch 1) from the zero state; at step s layer l
// runs block s - l, so a step's cell updates are one set of operations on the stacked
// gates (layers x 4n x 1), cell states and outputs (layers x n x 1), written in place.
void lstm_wavefront(const Tensor& a, int64_t n_blocks, const TensorList& w_ih, const TensorList& w_hh,
                    const TensorList& b, const Tensor& gates, const Tensor& c, const Tensor& h, int64_t n) {
  const int64_t nl = static_cast<int64_t>(w_ih.size());
  // layer 0's input gates of every block, 4n x 1 each
  TensorList blocks = at::addmm(b[0], w_ih[0], at::tanh(a)).tensor_split(n_blocks, 1);
  TensorList G = gates.unbind(0), Hs = h.unbind(0);
  c.zero_();  // the zero state: f c vanishes in every layer's first update
  const bool fast = gates.scalar_type() == at::kFloat && gates.is_contiguous() && c.is_contiguous() &&
                    h.is_contiguous() && cell::exact_for(gates.numel());
  for (int64_t s = 0; s < n_blocks + nl - 1; ++s) {
    const int64_t lo = std::max<int64_t>(0, s - n_blocks + 1), hi = std::min<int64_t>(s, nl - 1);
    for (int64_t layer = lo; layer <= hi; ++layer) {
      const int64_t i = s - layer;  // its block
      if (layer == 0) {
        if (i) at::addmm_out(G[0], blocks[i], w_hh[0], Hs[0]);
        else G[0].copy_(blocks[0]);
      } else {  // the layer below's output of block i, from the previous step
        at::addmm_out(G[layer], b[layer], w_ih[layer], Hs[layer - 1]);
        if (i) G[layer].addmm_(w_hh[layer], Hs[layer]);
      }
    }
    if (fast) {  // the same bits in one loop (lstm_cell.cpp)
      float* hp = h.data_ptr<float>() + lo * n;
      cell::update(gates.data_ptr<float>() + lo * 4 * n, 4 * n, c.data_ptr<float>() + lo * n, n, 1,
                   c.data_ptr<float>() + lo * n, hp, hp, hi - lo + 1, n, 1);
      continue;
    }
    Tensor g = gates.slice(0, lo, hi + 1), cc = c.slice(0, lo, hi + 1), hh = h.slice(0, lo, hi + 1);
    g.slice(1, 0, 3 * n).sigmoid_();
    Tensor g_g = g.slice(1, 3 * n).tanh_();
    cc.mul_(g.slice(1, n, 2 * n)).addcmul_(g.slice(1, 0, n), g_g);
    at::tanh_out(hh, cc).mul_(g.slice(1, 2 * n, 3 * n));
  }
}

// fast_steps: the rollout's recursive steps j = start .. stop-1, each
// a_j = held + w_fb slots[j + in_off] (``first``: a_start given), then fast_step with its
// output written into outs[j + out_off]; the gates in gates_all (4n x K, rows i, f, o, g).
std::tuple<TensorList, TensorList> lstm_fast_steps(
    const std::optional<Tensor>& first, const Tensor& held, const Tensor& w_fb, const TensorList& slots,
    const TensorList& outs, TensorList hs, TensorList cs, int64_t start, int64_t stop, int64_t in_off,
    int64_t out_off, const TensorList& w_ih, const TensorList& w_hh, const TensorList& b,
    const Tensor& gates_all, const TensorList& gates_bias, int64_t n) {
  const int64_t layers = static_cast<int64_t>(w_ih.size());
  const int64_t K = gates_all.size(1);
  Tensor sig = gates_all.slice(0, 0, 3 * n), g_i = gates_all.slice(0, 0, n), g_f = gates_all.slice(0, n, 2 * n),
         g_o = gates_all.slice(0, 2 * n, 3 * n), g_g = gates_all.slice(0, 3 * n, 4 * n);
  Tensor gates = gates_all;
  const bool fast = gates_all.scalar_type() == at::kFloat && gates_all.is_contiguous() && cell::exact_for(3 * n * K);
  for (int64_t j = start; j < stop; ++j) {
    Tensor a = (j == start && first.has_value()) ? *first : gemm::addmm(held, w_fb, slots[j + in_off]);
    Tensor x = a.tanh_();
    for (int64_t layer = 0; layer < layers; ++layer) {
      if (hs[layer].size(1) == K) {  // the same sums as addmm(addmm(b, W_hh h), W_ih x), in the buffer
        gemm::addmm_out(gates, gates_bias[layer], w_hh[layer], hs[layer]);
        gemm::addmm_out(gates, gates, w_ih[layer], x);
      } else {  // a batch-1 state broadcast against the K columns of x
        gemm::addmm_out(gates, gemm::addmm(b[layer], w_hh[layer], hs[layer]), w_ih[layer], x);
      }
      Tensor h_new;
      const Tensor& cp = cs[layer];
      const bool last = layer == layers - 1;
      if (fast && cp.is_contiguous() && (cp.size(1) == K || cp.size(1) == 1) &&
          (!last || outs[j + out_off].is_contiguous())) {  // one loop (lstm_cell.cpp)
        Tensor c_new = at::empty({n, K}, gates_all.options());
        h_new = last ? outs[j + out_off] : at::empty_like(c_new);
        cell::forward_columns(gates, cp, c_new, h_new, n);
        hs[layer] = h_new;
        cs[layer] = c_new;
        x = h_new;
        continue;
      }
      sig.sigmoid_();
      Tensor g = g_g.tanh_();
      Tensor c_new = at::mul(g_f, cs[layer]).addcmul_(g_i, g);
      if (layer == layers - 1) {
        h_new = outs[j + out_off];
        at::tanh_out(h_new, c_new).mul_(g_o);
      } else {
        h_new = at::tanh(c_new).mul_(g_o);
      }
      hs[layer] = h_new;
      cs[layer] = c_new;
      x = h_new;
    }
  }
  return {hs, cs};
}
