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

// The build record: what this library was compiled for. setup.py generates
// diffkfc_build_config.h (full torch version, CUDA architectures, CPU level); other builds
// (CMake) record what the headers say. The record is one string literal with a marker, so
// diffkfc/ops/extension.py can also read it from the file of a library that does not load
// (built for another torch): fields "k=v" separated by ';', lists by ','.
#if defined(__has_include)
#if __has_include("diffkfc_build_config.h")
#include "diffkfc_build_config.h"
#endif
#endif
#ifndef DIFFKFC_BUILD_TORCH
#define DIFFKFC_BUILD_TORCH TORCH_VERSION
#endif
#ifndef DIFFKFC_BUILD_CUDA_ARCHS
#define DIFFKFC_BUILD_CUDA_ARCHS "unknown"
#endif
#ifndef DIFFKFC_BUILD_CPU_ARCH
#define DIFFKFC_BUILD_CPU_ARCH "unknown"
#endif
#define DIFFKFC_STR_(x) #x
#define DIFFKFC_STR(x) DIFFKFC_STR_(x)
#ifdef DIFFKFC_WITH_CUDA
#include <cuda.h>  // CUDA_VERSION, e.g. 13000 for CUDA 13.0
#define DIFFKFC_BUILD_CUDA DIFFKFC_STR(CUDA_VERSION)
#else
#define DIFFKFC_BUILD_CUDA "none"
#undef DIFFKFC_BUILD_CUDA_ARCHS
#define DIFFKFC_BUILD_CUDA_ARCHS ""
#endif
#ifdef NDEBUG
#define DIFFKFC_BUILD_DEBUG "0"
#else
#define DIFFKFC_BUILD_DEBUG "1"
#endif
#ifdef __VERSION__
#define DIFFKFC_BUILD_CXX __VERSION__
#else
#define DIFFKFC_BUILD_CXX "unknown"
#endif

// External linkage and `used`: the whole literal, marker included, stays in the library.
extern "C" __attribute__((used)) const char diffkfc_build_record[] =
    "diffkfc-build-info:torch=" DIFFKFC_BUILD_TORCH ";cuda=" DIFFKFC_BUILD_CUDA ";archs=" DIFFKFC_BUILD_CUDA_ARCHS
    ";cpu_arch=" DIFFKFC_BUILD_CPU_ARCH ";cxx=" DIFFKFC_BUILD_CXX ";debug=" DIFFKFC_BUILD_DEBUG;

namespace {
constexpr size_t kMarkerLength = sizeof("diffkfc-build-info:") - 1;

std::string build_info() { return std::string(diffkfc_build_record + kMarkerLength); }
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
  // The build record above (without its marker), for the check in diffkfc/ops/extension.py.
  m.def("build_info() -> str", &build_info);
}
