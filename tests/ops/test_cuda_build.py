"""The CUDA kernels build without a GPU (SPEC §2.4).

Every ``csrc/cuda/*.cu`` includes only CUDA headers, so ``nvcc -c`` compiles it here and in
CI. Each file is compiled once for sm_80 (all files in parallel) with ``--resource-usage``;
the tests then check that every file compiles and that no kernel spills to local memory
(the common Dh = 64 attention specialisations must be present). The torch glue
(``ops_cuda.cpp``) needs CUDA torch headers; where the CPU wheel lacks only the generated
``c10/cuda/impl/cuda_cmake_macros.h``, a stub of it lets ``g++ -fsyntax-only`` check it.
Skips (with the reason) without ``nvcc`` / ``g++``.
"""
from __future__ import annotations

import os
import re
import shutil
import subprocess
import sysconfig
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
CUDA_DIR = ROOT / "csrc" / "cuda"
SOURCES = sorted(p.name for p in CUDA_DIR.glob("*.cu"))
NVCC = shutil.which("nvcc")
ARCH = "-gencode=arch=compute_80,code=sm_80"
# setup.py's nvcc flags plus the defines torch's CUDAExtension adds, so the report matches the build.
TORCH_DEFINES = [f"-D__CUDA_NO_{x}__" for x in ("HALF_OPERATORS", "HALF_CONVERSIONS", "BFLOAT16_CONVERSIONS", "HALF2_OPERATORS")]
NVCC_FLAGS = ["-c", "-std=c++17", "-O3", "--use_fast_math", "--expt-relaxed-constexpr", *TORCH_DEFINES, ARCH,
              "--resource-usage"]
TIMEOUT_S = 300

# The Dh = 64 fast-path attention kernels (mangled template arguments <T, VEC, NCH, G=8, EXACT>).
DMA_KERNELS = ("dma_fwd_kernel", "dma_bwd_dq_kernel", "dma_bwd_dkdv_kernel")
DH64_ARGS = {
    "float32": "IfLi4ELi2ELi8ELb1E",
    "float16": "I6__halfLi8ELi1ELi8ELb1E",
    "bfloat16": "I13__nv_bfloat16Li8ELi1ELi8ELb1E",
}

needs_nvcc = pytest.mark.skipif(NVCC is None, reason="nvcc not on PATH: the CUDA kernels cannot be compile-checked")

_ENTRY = re.compile(r"Compiling entry function '([^']+)' for '(sm_\w+)'")
_FRAME = re.compile(r"(\d+) bytes stack frame, (\d+) bytes spill stores, (\d+) bytes spill loads")
_REGS = re.compile(r"Used (\d+) registers")


def parse_resource_usage(text: str) -> dict[str, dict[str, int]]:
    """``{mangled kernel: {registers, stack, spill_stores, spill_loads}}`` from ptxas' report."""
    kernels: dict[str, dict[str, int]] = {}
    current = None
    for line in text.splitlines():
        m = _ENTRY.search(line)
        if m:
            current = m.group(1)
            kernels[current] = {"registers": -1, "stack": -1, "spill_stores": -1, "spill_loads": -1}
            continue
        if current is None:
            continue
        m = _FRAME.search(line)
        if m:
            kernels[current].update(stack=int(m.group(1)), spill_stores=int(m.group(2)), spill_loads=int(m.group(3)))
        m = _REGS.search(line)
        if m:
            kernels[current]["registers"] = int(m.group(1))
    return kernels


def demangle(names: list[str]) -> dict[str, str]:
    tool = shutil.which("cu++filt") or shutil.which("c++filt")
    if tool is None or not names:
        return {n: n for n in names}
    res = subprocess.run([tool], input="\n".join(names), capture_output=True, text=True)
    out = res.stdout.splitlines()
    return dict(zip(names, out)) if res.returncode == 0 and len(out) == len(names) else {n: n for n in names}


def _nvcc(source: str, out_dir: Path) -> subprocess.CompletedProcess:
    cmd = [NVCC, *NVCC_FLAGS, str(CUDA_DIR / source), "-o", str(out_dir / (source + ".o"))]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=TIMEOUT_S, cwd=CUDA_DIR)


def _torch_include() -> Path | None:
    try:
        import torch
    except ImportError:
        return None
    inc = Path(torch.__file__).parent / "include"
    return inc if (inc / "c10" / "cuda" / "CUDAGuard.h").exists() else None


def _cuda_include() -> Path | None:
    homes = [os.environ.get("CUDA_HOME"), os.environ.get("CUDA_PATH")]
    homes += [str(Path(NVCC).resolve().parents[1])] if NVCC else []
    homes += ["/usr/local/cuda"]
    for home in filter(None, homes):
        if (Path(home) / "include" / "cuda_runtime_api.h").exists():
            return Path(home) / "include"
    return None


def _glue_syntax(out_dir: Path) -> subprocess.CompletedProcess | str:
    """``g++ -fsyntax-only`` of the torch glue, or the reason it cannot run."""
    cxx, tinc, cinc = shutil.which("g++"), _torch_include(), _cuda_include()
    if cxx is None or tinc is None or cinc is None:
        return f"needs g++, torch's c10/cuda headers and CUDA headers (g++={cxx}, torch={tinc}, cuda={cinc})"
    includes = []
    if not (tinc / "c10" / "cuda" / "impl" / "cuda_cmake_macros.h").exists():  # CPU wheel: stub the generated header
        stub = out_dir / "stub" / "c10" / "cuda" / "impl"
        stub.mkdir(parents=True, exist_ok=True)
        (stub / "cuda_cmake_macros.h").write_text("#pragma once\n#define C10_CUDA_BUILD_SHARED_LIBS\n")
        includes.append(f"-I{out_dir / 'stub'}")
    includes += ["-isystem", str(tinc), "-isystem", str(tinc / "torch" / "csrc" / "api" / "include")]
    includes += ["-isystem", str(cinc), "-isystem", sysconfig.get_paths()["include"]]
    cmd = [cxx, "-std=c++17", "-fsyntax-only", "-Wall", "-Wextra", "-DDIFFKFC_WITH_CUDA", *includes,
           str(CUDA_DIR / "ops_cuda.cpp")]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=TIMEOUT_S, cwd=CUDA_DIR)


@pytest.fixture(scope="module")
def builds(tmp_path_factory):
    """Compile every .cu (and syntax-check the glue) once, in parallel."""
    out_dir = tmp_path_factory.mktemp("cuda_build")
    with ThreadPoolExecutor(max_workers=len(SOURCES) + 1) as pool:
        glue = pool.submit(_glue_syntax, out_dir)
        jobs = {s: pool.submit(_nvcc, s, out_dir) for s in SOURCES} if NVCC else {}
        results = {s: j.result() for s, j in jobs.items()}
        results["ops_cuda.cpp"] = glue.result()
    return results


def _usage(builds) -> dict[str, dict[str, int]]:
    usage: dict[str, dict[str, int]] = {}
    for s in SOURCES:
        usage.update(parse_resource_usage(builds[s].stdout + builds[s].stderr))
    return usage


def test_sources_present():
    for name in ("kernels.h", "dma_kernel.cu", "dilate_kernel.cu", "dct_kernel.cu", "ops_cuda.cpp"):
        assert (CUDA_DIR / name).exists(), name


def test_kernel_sources_include_only_cuda_headers():
    """SPEC §2.4: no torch / ATen / c10 in the .cu files or kernels.h."""
    for path in [*CUDA_DIR.glob("*.cu"), *CUDA_DIR.glob("*.cuh"), CUDA_DIR / "kernels.h"]:
        includes = re.findall(r'^\s*#\s*include\s*[<"]([^>"]+)[>"]', path.read_text(), re.M)
        bad = [i for i in includes if i.split("/")[0] in ("torch", "ATen", "c10", "Python.h")]
        assert not bad, f"{path.name} includes {bad}"


@needs_nvcc
@pytest.mark.parametrize("source", SOURCES)
def test_kernel_compiles(builds, source):
    res = builds[source]
    assert res.returncode == 0, f"nvcc failed on {source}:\n{res.stderr[-4000:]}"
    assert parse_resource_usage(res.stdout + res.stderr), f"no ptxas report for {source}"


@needs_nvcc
def test_no_local_memory_spills(builds):
    usage = _usage(builds)
    names = demangle(sorted(usage))
    table = "\n".join(
        f"  {u['registers']:4d} regs  {u['stack']:4d} B stack  {u['spill_stores']:4d}/{u['spill_loads']:4d} B spill  "
        f"{names[k][:150]}"
        for k, u in sorted(usage.items())
    )
    print(f"\nptxas resource usage ({ARCH}):\n{table}")
    spilled = {names[k]: u for k, u in usage.items() if u["spill_stores"] > 0 or u["spill_loads"] > 0}
    assert not spilled, f"kernels spill to local memory: {spilled}"


@needs_nvcc
@pytest.mark.parametrize("dtype", sorted(DH64_ARGS))
def test_dh64_fast_path_built(builds, dtype):
    """The common Dh = 64 attention kernels exist, with no stack frame and no spills."""
    usage = _usage(builds)
    for kernel in DMA_KERNELS:
        found = [u for k, u in usage.items() if kernel in k and DH64_ARGS[dtype] in k]
        assert found, f"{kernel} has no Dh = 64 {dtype} specialisation"
        for u in found:
            assert u["stack"] == 0 and u["spill_stores"] == 0 and u["spill_loads"] == 0, (kernel, dtype, u)


def test_glue_syntax(builds):
    res = builds["ops_cuda.cpp"]
    if isinstance(res, str):
        pytest.skip(res)
    errors = [line for line in res.stderr.splitlines() if "error" in line or "warning" in line]
    errors = [e for e in errors if "c++20" not in e and "bit-field" not in e]  # torch headers under -std=c++17
    assert res.returncode == 0 and not errors, f"ops_cuda.cpp:\n{res.stderr[-4000:]}"
