// diffkfc operator schemas (one place) and the Python module stub.
//
// Kernels register elsewhere:
//   csrc/cpu/*.cpp   TORCH_LIBRARY_IMPL(diffkfc, CPU, m)
//   csrc/cuda/*.cpp  TORCH_LIBRARY_IMPL(diffkfc, CUDA, m)  (glue around csrc/cuda/*.cu)
// Shared argument checks live in csrc/checks.h.
#include <Python.h>
#include <torch/library.h>
#include <torch/version.h>

#include <string>

extern "C" {
// Importing diffkfc._C only loads the library so that the registrations below run.
PyObject* PyInit__C(void) {
  static struct PyModuleDef module_def = {PyModuleDef_HEAD_INIT, "_C", nullptr, -1, nullptr};
  return PyModule_Create(&module_def);
}
}

namespace {
std::string build_info() {
  std::string info = "torch=" TORCH_VERSION;
#ifdef DIFFKFC_WITH_CUDA
  info += ";cuda=1";
#else
  info += ";cuda=0";
#endif
  return info;
}
}  // namespace

TORCH_LIBRARY(diffkfc, m) {
  // Dilated mask attention, SPEC 2.1. q, k, v: [B, H, N, Dh]; valid: [B, N] bool.
  // Returns out [B, H, N, Dh] (input dtype) and lse [B, H, N] float32, the log-sum-exp
  // of the scaled scores over the allowed keys (-inf where a query has none).
  m.def("dma_forward(Tensor q, Tensor k, Tensor v, Tensor valid, int window, float scale) -> (Tensor, Tensor)");
  // Gradients of dma_forward given grad_out, the saved out and lse.
  m.def(
      "dma_backward(Tensor grad_out, Tensor q, Tensor k, Tensor v, Tensor valid, Tensor out, Tensor lse, "
      "int window, float scale) -> (Tensor, Tensor, Tensor)");
  // Valid-token dilation, SPEC 2.2. valid: [B, N] bool; pad: [B, N] bool or None.
  m.def("dilate_mask(Tensor valid, int window, Tensor? pad) -> Tensor");
  // DCT smoothness loss and gradient, SPEC 2.3. x: [B, N, D]; key_idx: [B, K] int64;
  // key_val: [B, K, D]; lengths: [B] int64. Returns loss [B] float32 (float64 for float64 x)
  // and grad [B, N, D] (x's dtype).
  m.def(
      "dct_smoothness(Tensor x, Tensor key_idx, Tensor key_val, Tensor lengths, int half_window, "
      "int n_basis) -> (Tensor, Tensor)");
  // Build information, for the import-time check in diffkfc/ops.py.
  m.def("build_info() -> str", &build_info);
}
