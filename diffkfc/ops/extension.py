"""Loading the compiled extension ``diffkfc._C`` and checking it matches the running torch.

At import of :mod:`diffkfc.ops`, :func:`load` imports ``diffkfc._C`` (which registers the
``torch.ops.diffkfc`` kernels) and compares the torch it was built for with the running one.
Nothing is printed then: :func:`extension_status` records what was found and why. At the
first use of an op, :func:`check_use` gives one warning if the extension is present but not
usable (it fails to load, or was built for another torch, or a CUDA tensor meets an
extension built without CUDA kernels), naming both versions and the command that fixes it;
with ``DIFFKFC_REQUIRE_EXT=1`` that is an error, raised at every use (for cluster jobs that
must not run on the slow reference path). An extension left out on purpose
(``DIFFKFC_NO_EXT=1``, or a pure-Python install without ``_C``) is a reason, not a warning.

The build records what it was built for (``csrc/ops.cpp``, ``build_info``): torch, CUDA,
CUDA architectures, CPU level. :func:`build_info` returns it as a dict, read from the loaded
library, or from the library file's bytes when it does not load.
"""
from __future__ import annotations

import importlib.util
import os
import re
import warnings
from dataclasses import dataclass

import torch

__all__ = ["build_info", "extension_status", "check_use", "ExtensionWarning", "REBUILD"]

REBUILD = ("rebuild for this torch: `pip install --no-build-isolation -e .` (a checkout) or "
           "`bash scripts/build_wheel.sh` (a wheel; see the README's Wheels section)")
_MARKER = b"diffkfc-build-info:"  # prefix of the build record in the library (csrc/ops.cpp)


class ExtensionWarning(UserWarning):
    """The compiled extension is present but cannot be used: ops run on ``reference``."""


@dataclass(frozen=True)
class _State:
    loaded: bool  # torch.ops.diffkfc kernels registered and usable
    present: bool  # a diffkfc/_C library exists
    reason: str  # why not loaded ("" if loaded)
    info: dict | None  # the build record, if readable


def _parse(record: str) -> dict:
    """The ``k=v;k=v`` build record as a dict with typed fields."""
    raw = dict(kv.split("=", 1) for kv in record.split(";") if "=" in kv)
    cuda = raw.get("cuda", "none")
    if cuda in ("0", "none", ""):
        cuda = None
    elif cuda == "1":  # records written before the CUDA version was kept
        cuda = "unknown"
    elif cuda.isdigit():  # CUDA_VERSION: 13000 is CUDA 13.0
        cuda = f"{int(cuda) // 1000}.{int(cuda) % 1000 // 10}"
    archs = raw.get("archs", "")
    return {
        "torch": raw.get("torch", "?"),
        "cuda": cuda,
        "cuda_archs": tuple(a for a in re.split(r"[;, ]+", archs) if a) if cuda else (),  # "" / "unknown"
        "cpu_arch": raw.get("cpu_arch", "unknown"),
        "compiler": raw.get("cxx", "unknown"),
        "debug": raw.get("debug", "0") == "1",
    }


def _record_from_file(path: str | None) -> dict | None:
    """The build record read from the library's bytes (it may not load)."""
    if not path or not os.path.exists(path):
        return None
    with open(path, "rb") as fh:
        data = fh.read()
    start = data.find(_MARKER)
    if start < 0:
        return None
    end = data.find(b"\0", start)
    return _parse(data[start + len(_MARKER):end].decode("utf-8", "replace"))


def _base(version: str) -> str:
    return version.split("+")[0]


def _mismatch(info: dict) -> str:
    """Why a loaded extension does not fit the running torch, or ""."""
    built, running = info["torch"], torch.__version__
    if _base(built) != _base(running):
        return f"diffkfc._C was built for torch {built} but torch {running} is running; {REBUILD}"
    if info["cuda"] not in (None, "unknown") and torch.version.cuda is not None:
        if info["cuda"].split(".")[0] != torch.version.cuda.split(".")[0]:
            return (f"diffkfc._C was built for CUDA {info['cuda']} (torch {built}) but torch {running} uses "
                    f"CUDA {torch.version.cuda}; {REBUILD}")
    return ""


def _library_path() -> str | None:
    try:
        spec = importlib.util.find_spec("diffkfc._C")
    except (ImportError, ValueError):
        return None
    return spec.origin if spec is not None else None


def _describe(torch_version: str, cuda: str | None) -> str:
    return f"torch {torch_version}" + (f", CUDA {cuda}" if cuda else "")


def _recorded() -> str:
    """The build record compiled into the loaded library."""
    return torch.ops.diffkfc.build_info()


def load() -> _State:
    """Import ``diffkfc._C`` and check it; never raises."""
    if os.environ.get("DIFFKFC_NO_EXT", "0") == "1":
        return _State(False, False, "DIFFKFC_NO_EXT=1", None)
    path = _library_path()
    if path is None:
        return _State(False, False, "diffkfc._C is not built (a pure-Python install, DIFFKFC_NO_EXT=1 at build); "
                      "build it with `pip install --no-build-isolation -e .`", None)
    try:
        from .. import _C  # noqa: F401  (registers the kernels)
    except (ImportError, OSError) as exc:  # built against another torch, or a missing library
        info = _record_from_file(path)
        built = _describe(info["torch"], info["cuda"]) if info else "an unknown torch"
        return _State(False, True, f"diffkfc._C (built for {built}) does not load into "
                      f"{_describe(torch.__version__, torch.version.cuda)}: {type(exc).__name__}: {exc}; {REBUILD}",
                      info)
    info = _parse(_recorded())
    why = _mismatch(info)
    return _State(not why, True, why, info)


_STATE = load()
_warned = False


def loaded() -> bool:
    """Whether the ``torch.ops.diffkfc`` kernels of the extension can be used."""
    return _STATE.loaded


def has_cuda_kernels() -> bool:
    return _STATE.loaded and bool(_STATE.info and _STATE.info["cuda"])


def reason() -> str:
    """Why the extension is not used ("" if it is)."""
    return _STATE.reason


def build_info() -> dict | None:
    """What ``diffkfc._C`` was built for, or None where there is no ``_C``.

    Keys: ``torch`` (the version it was compiled against), ``cuda`` (CUDA version of the
    CUDA kernels, None for a CPU-only build), ``cuda_archs`` (``TORCH_CUDA_ARCH_LIST`` of the
    build, e.g. ``("8.0", "8.6", "8.9", "9.0+PTX")``), ``cpu_arch`` (the ``-march`` level),
    ``compiler``, ``debug``, plus ``loaded`` and ``reason`` (as :func:`extension_status`).
    """
    if _STATE.info is None:
        return None
    return {**_STATE.info, "loaded": _STATE.loaded, "reason": _STATE.reason}


def _required() -> bool:
    return os.environ.get("DIFFKFC_REQUIRE_EXT", "0") == "1"


def _problem(device: torch.device) -> str:
    """What to warn about for an op on ``device`` ("" if nothing)."""
    if not _STATE.loaded:
        return _STATE.reason if (_STATE.present or _required()) else ""
    if device.type == "cuda" and not has_cuda_kernels():
        return (f"diffkfc._C was built without CUDA kernels (for torch {_STATE.info['torch']}) but ops run on "
                f"CUDA tensors with torch {torch.__version__} (CUDA {torch.version.cuda}); "
                "rebuild where nvcc is present (DIFFKFC_FORCE_CUDA=1 without a visible GPU): "
                f"{REBUILD}")
    return ""


def check_use(device: torch.device) -> None:
    """Called by every op: one :class:`ExtensionWarning` the first time the extension is
    present but unusable; a ``RuntimeError`` every time under ``DIFFKFC_REQUIRE_EXT=1``."""
    global _warned
    if _STATE.loaded and (device.type != "cuda" or has_cuda_kernels()):
        return
    if (_warned and not _required()) or torch.compiler.is_compiling():
        return
    why = _problem(device)
    if not why:
        return
    if _required():
        raise RuntimeError(f"DIFFKFC_REQUIRE_EXT=1 and the compiled kernels cannot be used: {why}")
    _warned = True
    warnings.warn(f"{why}. Running on the slower fallback backends (extension_status() says why).",
                  ExtensionWarning, stacklevel=3)


def extension_status() -> dict:
    """What was found at import: extension loaded, CUDA kernels built, Triton, reasons.

    Asking imports Triton (to report whether its kernels load); ops themselves import it
    only when they may use it.
    """
    from .backends import triton as triton_backend

    ok, why = triton_backend.import_status()
    return {
        "extension": _STATE.loaded,
        "cuda_kernels": has_cuda_kernels(),
        "extension_reason": _STATE.reason,
        "triton": ok,
        "triton_reason": why,
    }
