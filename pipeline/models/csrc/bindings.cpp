// The Python module of the rollout loops (pipeline/models/native.py).
#include "loops.h"

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  pybind11::class_<Saved, std::shared_ptr<Saved>>(m, "Saved");
  m.def("forward", &forward, "pipeline.models.fused.Rollout.forward's arithmetic");
  m.def("backward", &backward, "pipeline.models.fused.Rollout.backward's arithmetic");
  m.def("lstm_wavefront", &lstm_wavefront, "pipeline.models.lstm.LSTMDynamics._wavefront");
  m.def("lstm_fast_steps", &lstm_fast_steps, "pipeline.models.lstm.LSTMDynamics.fast_steps");
  m.def("adam_step", &adam_step, "torch.optim.Adam's foreach step, one loop per parameter (optimizer.py)");
  m.def("adam_fma_rounding", &adam_fma_rounding, "whether ATen rounds its fmadd once here");
  m.def("small_bmm", &gemm::bmm, "at::bmm, by small_gemm.cpp's loop where it gives the same bits here");
  m.def("small_baddbmm", &gemm::baddbmm, "at::baddbmm, by small_gemm.cpp's loop where it gives the same bits here");
  m.def("small_addmm", &gemm::addmm, "at::addmm, by small_gemm.cpp's loop where it gives the same bits here");
  m.def("small_gemm_runs", &gemm::runs, "whether small_gemm.cpp's loop computes (m, k, n, add, batched) here");
  m.def("lstm_cell_exact", &cell::exact, "whether lstm_cell.cpp's kernels give ATen's bits here (then they run)");
}
