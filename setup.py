"""Build script for diffkfc and its compiled extension ``diffkfc._C``.

Environment knobs (all optional):

* ``DIFFKFC_NO_EXT=1``      install the pure-Python package (reference backend only).
* ``DIFFKFC_FORCE_CPU=1``   build only the CPU kernels even where CUDA is present.
* ``DIFFKFC_FORCE_CUDA=1``  build the CUDA kernels even if no GPU is visible (needs nvcc
                            and a CUDA build of torch).
* ``DIFFKFC_CPU_ARCH``      value for ``-march`` (default ``native``; use e.g.
                            ``x86-64-v3`` when building a wheel for other machines,
                            ``none`` to pass no ``-march``).
* ``DIFFKFC_DEBUG=1``       build with ``-O0 -g``.
* ``TORCH_CUDA_ARCH_LIST``  CUDA architectures, honoured by torch's build helpers.
"""
import glob
import os

from setuptools import setup


def _flag(name: str) -> bool:
    return os.environ.get(name, "0").lower() in ("1", "true", "yes", "on")


def _extensions():
    if _flag("DIFFKFC_NO_EXT"):
        return [], {}
    import torch
    from torch.utils.cpp_extension import BuildExtension, CppExtension, CUDAExtension, CUDA_HOME

    here = os.path.dirname(os.path.abspath(__file__))
    rel = lambda paths: sorted(os.path.relpath(p, here) for p in paths)  # noqa: E731
    sources = rel(glob.glob(os.path.join(here, "csrc", "*.cpp")) + glob.glob(os.path.join(here, "csrc", "cpu", "*.cpp")))
    cuda_sources = rel(glob.glob(os.path.join(here, "csrc", "cuda", "*.cu")) + glob.glob(os.path.join(here, "csrc", "cuda", "*.cpp")))

    debug = _flag("DIFFKFC_DEBUG")
    arch = os.environ.get("DIFFKFC_CPU_ARCH", "native")
    cxx = ["-O0", "-g"] if debug else ["-O3", "-fopenmp-simd", "-DNDEBUG"]
    if arch and arch != "none" and not debug:
        cxx.append(f"-march={arch}")
    cxx += ["-std=c++17", "-fopenmp"]

    want_cuda = not _flag("DIFFKFC_FORCE_CPU") and (
        (torch.cuda.is_available() and CUDA_HOME is not None) or _flag("DIFFKFC_FORCE_CUDA")
    ) and torch.version.cuda is not None
    if want_cuda:
        nvcc = ["-O3", "--use_fast_math", "-std=c++17", "-lineinfo", "--expt-relaxed-constexpr"]
        if debug:
            nvcc = ["-O0", "-g", "-G", "-std=c++17"]
        ext = CUDAExtension(
            "diffkfc._C",
            sources + cuda_sources,
            define_macros=[("DIFFKFC_WITH_CUDA", "1")],
            extra_compile_args={"cxx": cxx, "nvcc": nvcc},
            extra_link_args=["-fopenmp"],
        )
    else:
        ext = CppExtension(
            "diffkfc._C",
            sources,
            define_macros=[],
            extra_compile_args={"cxx": cxx},
            extra_link_args=["-fopenmp"],
        )
    return [ext], {"build_ext": BuildExtension.with_options(no_python_abi_suffix=True)}


ext_modules, cmdclass = _extensions()
setup(
    ext_modules=ext_modules,
    cmdclass=cmdclass,
)
