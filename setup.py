"""Build script for diffkfc and its compiled extension ``diffkfc._C``.

Environment knobs (all optional):

* ``DIFFKFC_NO_EXT=1``      install the pure-Python package (reference backend only).
* ``DIFFKFC_FORCE_CPU=1``   build only the CPU kernels even where CUDA is present.
* ``DIFFKFC_FORCE_CUDA=1``  build the CUDA kernels even if no GPU is visible (needs nvcc
                            and a CUDA build of torch).
* ``DIFFKFC_CPU_ARCH``      value for ``-march``. Default: ``native`` for in-place and
                            editable builds (this machine only), ``x86-64-v2`` for wheels
                            (portable); ``none`` passes no ``-march``.
* ``DIFFKFC_LOCAL_VERSION`` ``auto`` appends the torch / CUDA pair to the version
                            (``0.1.0+cu130torch2.11``, ``0.1.0+cputorch2.13``), any other value
                            is appended as given; unset: ``0.1.0`` (sdists, editable installs).
                            ``scripts/build_wheel.sh`` sets ``auto``.
* ``DIFFKFC_NVCC_THREADS``  ``nvcc --threads`` (default 4): architectures compiled in parallel.
* ``DIFFKFC_DEBUG=1``       build with ``-O0 -g``.
* ``TORCH_CUDA_ARCH_LIST``  CUDA architectures, honoured by torch's build helpers (and
                            recorded in the build, see ``diffkfc.ops.build_info()``).

The build writes ``diffkfc_build_config.h`` (torch version, CUDA architectures, CPU level)
into its temporary directory; ``csrc/ops.cpp`` compiles it into the library's build record.
"""
import glob
import os
import platform
import re

from setuptools import setup

BASE_VERSION = "0.1.0"


def _flag(name: str) -> bool:
    return os.environ.get(name, "0").lower() in ("1", "true", "yes", "on")


def _want_cuda(torch) -> bool:
    from torch.utils.cpp_extension import CUDA_HOME

    return not _flag("DIFFKFC_FORCE_CPU") and (
        (torch.cuda.is_available() and CUDA_HOME is not None) or _flag("DIFFKFC_FORCE_CUDA")
    ) and torch.version.cuda is not None


def _version() -> str:
    """``BASE_VERSION``, with the local part ``DIFFKFC_LOCAL_VERSION`` asks for."""
    local = os.environ.get("DIFFKFC_LOCAL_VERSION", "")
    if not local:
        return BASE_VERSION
    if local == "auto":
        if _flag("DIFFKFC_NO_EXT"):
            return BASE_VERSION  # a pure-Python wheel runs with any torch
        import torch

        torch_mm = ".".join(torch.__version__.split("+")[0].split(".")[:2])
        kernels = "cu" + torch.version.cuda.replace(".", "") if _want_cuda(torch) else "cpu"
        local = f"{kernels}torch{torch_mm}"
    if not re.fullmatch(r"[A-Za-z0-9]+(\.[A-Za-z0-9]+)*", local):
        raise ValueError(f"DIFFKFC_LOCAL_VERSION must be a PEP 440 local version (letters, digits, dots), got {local!r}")
    return f"{BASE_VERSION}+{local}"


def _cpu_arch(local_build: bool) -> str:
    """``-march`` value: ``DIFFKFC_CPU_ARCH``, else native for this machine's own builds and a
    portable level for wheels; "" for none."""
    arch = os.environ.get("DIFFKFC_CPU_ARCH", "")
    if not arch:
        if platform.machine().lower() not in ("x86_64", "amd64"):
            return "native" if local_build else ""
        arch = "native" if local_build else "x86-64-v2"
    return "" if arch == "none" else arch


def _extensions():
    if _flag("DIFFKFC_NO_EXT"):
        return [], {}
    import torch
    from torch.utils.cpp_extension import BuildExtension, CppExtension, CUDAExtension

    here = os.path.dirname(os.path.abspath(__file__))
    rel = lambda paths: sorted(os.path.relpath(p, here) for p in paths)  # noqa: E731
    sources = rel(glob.glob(os.path.join(here, "csrc", "*.cpp")) + glob.glob(os.path.join(here, "csrc", "cpu", "*.cpp")))
    cuda_sources = rel(glob.glob(os.path.join(here, "csrc", "cuda", "*.cu")) + glob.glob(os.path.join(here, "csrc", "cuda", "*.cpp")))

    debug = _flag("DIFFKFC_DEBUG")
    cxx = ["-O0", "-g"] if debug else ["-O3", "-fopenmp-simd", "-DNDEBUG"]
    cxx += ["-std=c++17", "-fopenmp"]

    want_cuda = _want_cuda(torch)
    if want_cuda:
        nvcc = ["-O3", "--use_fast_math", "-std=c++17", "-lineinfo", "--expt-relaxed-constexpr",
                f"--threads={os.environ.get('DIFFKFC_NVCC_THREADS', '4')}"]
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

    class Build(BuildExtension):
        """torch's ``BuildExtension`` plus the CPU level and the generated build record."""

        def build_extensions(self):
            local_build = bool(self.inplace or getattr(self, "editable_mode", False))
            arch = "" if debug else _cpu_arch(local_build)
            archs = os.environ.get("TORCH_CUDA_ARCH_LIST", "").strip() if want_cuda else ""
            if want_cuda and not archs:
                archs = "torch-default"  # torch picks the visible GPUs' architectures
            header = (
                "// Generated by setup.py: what diffkfc._C is built for (see csrc/ops.cpp).\n#pragma once\n"
                f'#define DIFFKFC_BUILD_TORCH "{torch.__version__}"\n'
                f'#define DIFFKFC_BUILD_CUDA_ARCHS "{",".join(re.split(r"[;, ]+", archs)) if archs else ""}"\n'
                f'#define DIFFKFC_BUILD_CPU_ARCH "{arch or "none"}"\n'
            )
            gen = os.path.abspath(os.path.join(self.build_temp, "diffkfc_generated"))
            os.makedirs(gen, exist_ok=True)
            path = os.path.join(gen, "diffkfc_build_config.h")
            if not os.path.exists(path) or open(path).read() != header:  # unchanged: no rebuild of ops.cpp
                with open(path, "w") as fh:
                    fh.write(header)
            for e in self.extensions:
                if gen not in e.include_dirs:
                    e.include_dirs.append(gen)
                flags = e.extra_compile_args["cxx"] if isinstance(e.extra_compile_args, dict) else e.extra_compile_args
                flags[:] = [f for f in flags if not f.startswith("-march=")] + ([f"-march={arch}"] if arch else [])
            super().build_extensions()

    return [ext], {"build_ext": Build.with_options(no_python_abi_suffix=True)}


ext_modules, cmdclass = _extensions()
setup(
    version=_version(),
    ext_modules=ext_modules,
    cmdclass=cmdclass,
)
