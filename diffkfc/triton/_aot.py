"""Compile the DMA kernels for a GPU target without a GPU; report registers, spills, MMA.

``python -m diffkfc.triton._aot [--arch 90] [--dtype float16 ...] [--dh 64 ...] [--window 2 64]``
prints one line per kernel with the block sizes :func:`diffkfc.triton.dma._blocks` picks,
the registers and stack (spill) bytes from ``cuobjdump -res-usage``, shared memory, and the
matrix instruction in the SASS (``HGMMA`` = Hopper wgmma, ``HMMA`` = mma.sync, ``DMMA`` =
float64). Uses the ``ptxas``/``cuobjdump`` shipped in the triton wheel. Must run with
``TRITON_INTERPRET`` unset (the interpreter replaces the JIT functions).
"""
from __future__ import annotations

import argparse
import os
import re
import subprocess
import tempfile
from dataclasses import dataclass

import torch
import triton
from triton.backends.compiler import GPUTarget
from triton.compiler import ASTSource

from . import _kernels as _k
from . import dma

_TY = {torch.float16: "fp16", torch.bfloat16: "bf16", torch.float32: "fp32", torch.float64: "fp64"}
_DATA = {"Q", "K", "V", "OUT", "DO", "DQ", "DK", "DV"}
KERNELS = {
    "fwd": _k._dma_fwd_kernel,
    "dq": _k._dma_bwd_dq_kernel,
    "dkdv": _k._dma_bwd_dkdv_kernel,
    "pre": _k._dma_bwd_preprocess_kernel,
}


@dataclass
class Report:
    kind: str
    dtype: str
    dh: int
    window: int
    blocks: tuple
    regs: int
    spill_bytes: int
    shared_bytes: int
    mma: str

    def __str__(self) -> str:
        return (f"{self.kind:5s} {self.dtype} Dh={self.dh:<3d} w={self.window:<4d} blocks={self.blocks} "
                f"regs={self.regs} spill={self.spill_bytes} smem={self.shared_bytes} {self.mma}")


def _source(fn, dtype: torch.dtype, consts: dict, scale_ty: str = "fp32") -> ASTSource:
    """The signature the JIT would build for contiguous, 16-byte aligned tensors (Python
    float scales as ``scale_ty``: ``fp32`` from the JIT, ``fp64`` from Inductor's launcher)."""
    acc = "fp64" if dtype == torch.float64 else "fp32"
    sig, cx, attrs = {}, {}, {}
    for i, name in enumerate(fn.arg_names):
        if name in consts:
            sig[name], cx[name] = "constexpr", consts[name]
        elif name in _DATA or name in ("VALID", "LSE", "DELTA", "SEED"):
            kinds = {"VALID": "i8", "SEED": "i64", "LSE": acc, "DELTA": acc}
            sig[name] = "*" + (_TY[dtype] if name in _DATA else kinds[name])
            attrs[(i,)] = [["tt.divisibility", 16]]
        elif name.startswith("s_") and name.endswith("d"):  # unit stride: specialised to 1
            sig[name], cx[name] = "constexpr", 1
        elif name.startswith("s_"):
            sig[name] = "i32"
            attrs[(i,)] = [["tt.divisibility", 16]]
        else:
            if "scale" in name:
                sig[name] = scale_ty
            elif name == "INV_KEEP" or (name == "DROP_P" and consts.get("DRAWS") != 8):
                sig[name] = "fp32"
            else:  # sizes, the window, and the 16-bit stream's integer threshold DROP_P
                sig[name] = "i32"
    return ASTSource(fn, sig, constexprs=cx, attrs=attrs)


def _tool(name: str) -> str:
    import triton.backends.nvidia as nv

    return os.path.join(os.path.dirname(nv.__file__), "bin", name)


def _resources(cubin: bytes) -> tuple[int, int, str]:
    with tempfile.NamedTemporaryFile(suffix=".cubin") as f:
        f.write(cubin)
        f.flush()
        res = subprocess.run([_tool("cuobjdump"), "-res-usage", f.name], capture_output=True, text=True, check=True).stdout
        sass = subprocess.run([_tool("cuobjdump"), "-sass", f.name], capture_output=True, text=True, check=True).stdout
    regs, stack = re.search(r"REG:(\d+)", res), re.search(r"STACK:(\d+)", res)
    return int(regs.group(1)), int(stack.group(1)), sass


def compile_kernel(kind: str, dtype: torch.dtype, dh: int, window: int, arch: int = 90,
                   scale_ty: str = "fp32", dropout: bool = False, draws: int = 4) -> Report:
    """Compile one kernel with the production block sizes for ``arch`` and report
    (``dropout``: the attention-dropout variant of :mod:`diffkfc.triton.attention`, with
    ``draws`` keys a Philox call)."""
    block_d = max(16, triton.next_power_of_2(dh))
    fake_q = torch.empty(128, 8, 1, dh, dtype=dtype)  # as many heads as the benchmarks' B 128, H 8
    interpreting = dma._interpreting
    dma._interpreting = lambda t: False  # block sizes of a GPU run (fake_q lives on the CPU)
    try:
        cfg = dma._blocks("dq" if kind == "pre" else kind, fake_q, block_d, window, dropout=dropout)
        prec = dma._precision(dtype)
    finally:
        dma._interpreting = interpreting
    fn = KERNELS[kind]
    if kind == "pre":
        consts = dict(BLOCK_M=16 if block_d > 128 else 32, BLOCK_D=block_d, DH=dh)
        cfg = dma._Blocks(consts["BLOCK_M"], 0, 4, 1)
    else:
        consts = dict(BLOCK_M=cfg.block_m, BLOCK_N=cfg.block_n, BLOCK_D=block_d,
                      F64=dtype == torch.float64, PREC=prec, UPCAST=False, DH=dh,
                      BAND=window < 195,  # as for N = 196 frames: no band test for a global window
                      DROPOUT=dropout, DRAWS=draws, **({} if kind == "dkdv" else dict(AHEAD=dma._ahead(kind, cfg))))
    ck = triton.compile(_source(fn, dtype, consts, scale_ty), target=GPUTarget("cuda", arch, 32),
                        options=dict(num_warps=cfg.num_warps, num_stages=cfg.num_stages))
    regs, spill, sass = _resources(ck.asm["cubin"])
    mma = next((m for m in ("HGMMA", "HMMA", "DMMA") if m in sass), "FMA")
    return Report(kind + (f"+drop{draws}" if dropout else ""), _TY[dtype], dh, window, tuple(cfg), regs, spill,
                  ck.metadata.shared, mma)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--arch", type=int, default=90)
    p.add_argument("--dtype", nargs="+", default=["float16", "bfloat16", "float32", "float64"])
    p.add_argument("--dh", nargs="+", type=int, default=[16, 32, 64, 80, 128, 256])
    p.add_argument("--window", nargs="+", type=int, default=[2, 64])
    p.add_argument("--kind", nargs="+", default=list(KERNELS))
    p.add_argument("--scale-type", default="fp32", choices=["fp32", "fp64"],
                   help="type of the float scale arguments (fp64: as torch.compile / Inductor launches)")
    p.add_argument("--dropout", action="store_true", help="also the attention-dropout variants (fwd, dq, dkdv)")
    p.add_argument("--draws", type=int, nargs="+", default=[4], choices=[4, 8],
                   help="keys a Philox call of the dropout variants (DIFFKFC_TRITON_DROPOUT_DRAWS)")
    args = p.parse_args(argv)
    for dt in args.dtype:
        for dh in args.dh:
            for w in args.window:
                for kind in args.kind:
                    print(compile_kernel(kind, getattr(torch, dt), dh, w, args.arch, args.scale_type), flush=True)
                    for draws in args.draws if args.dropout and kind != "pre" and dt != "float64" else ():
                        print(compile_kernel(kind, getattr(torch, dt), dh, w, args.arch, args.scale_type, True,
                                             draws), flush=True)


if __name__ == "__main__":
    main()
