"""The extension's build record and the check against the running torch (issue 13).

``build_info()`` fields; the local version setup.py gives wheels; a simulated mismatch (the
recorded torch version monkeypatched) gives one warning naming both versions and the fix,
and with ``DIFFKFC_REQUIRE_EXT=1`` an error; a missing extension stays a quiet reason.
"""
from __future__ import annotations

import re
import subprocess
import sys
import warnings
from pathlib import Path

import pytest
import torch

import diffkfc.ops as ops
from diffkfc.ops import extension

ROOT = Path(__file__).resolve().parents[2]
needs_ext = pytest.mark.skipif(not extension.loaded(), reason=f"extension not loaded: {extension.reason()}")


def _torch_minor(version: str) -> str:
    return ".".join(version.split("+")[0].split(".")[:2])


@needs_ext
def test_build_info_fields():
    info = ops.build_info()
    assert set(info) >= {"torch", "cuda", "cuda_archs", "cpu_arch", "compiler", "debug", "loaded", "reason"}
    assert info["loaded"] is True and info["reason"] == ""
    assert info["torch"].split("+")[0] == torch.__version__.split("+")[0]
    assert (info["cuda"] is not None) == ops.extension_status()["cuda_kernels"]
    if info["cuda"] is None:
        assert info["cuda_archs"] == ()
    else:
        assert re.fullmatch(r"\d+\.\d+", info["cuda"]) and info["cuda_archs"], info
    assert info["cpu_arch"] in ("native", "x86-64-v2", "x86-64-v3", "none", "unknown") or info["cpu_arch"], info


@needs_ext
def test_build_record_is_readable_from_the_library_file():
    """The record is found in the file's bytes too (for a library that does not load)."""
    path = extension._library_path()
    assert extension._record_from_file(path) == extension._parse(extension._recorded())


def test_parse_record():
    info = extension._parse("torch=2.11.0+cu130;cuda=13000;archs=8.0,8.6,9.0+PTX;cpu_arch=x86-64-v2;cxx=12.2;debug=0")
    assert info == {"torch": "2.11.0+cu130", "cuda": "13.0", "cuda_archs": ("8.0", "8.6", "9.0+PTX"),
                    "cpu_arch": "x86-64-v2", "compiler": "12.2", "debug": False}
    assert extension._parse("torch=2.13.0;cuda=0")["cuda"] is None  # records before the CUDA version was kept


@pytest.mark.parametrize("local, expected", [
    ("auto", f"0.1.0+cputorch{_torch_minor(torch.__version__)}"),
    ("", "0.1.0"),
    ("cu130torch2.11", "0.1.0+cu130torch2.11"),
])
def test_local_version(local, expected):
    """setup.py's version: the torch / CUDA pair for wheels (CPU kernels here), plain otherwise."""
    env = {"PATH": "/usr/bin:/bin", "DIFFKFC_LOCAL_VERSION": local, "DIFFKFC_FORCE_CPU": "1"}
    res = subprocess.run([sys.executable, "setup.py", "--version"], cwd=ROOT, env=env, capture_output=True, text=True,
                         timeout=120)
    assert res.returncode == 0, res.stderr[-2000:]
    assert res.stdout.strip().splitlines()[-1] == expected


def test_local_version_rejects_bad_values():
    env = {"PATH": "/usr/bin:/bin", "DIFFKFC_LOCAL_VERSION": "cu 130", "DIFFKFC_NO_EXT": "1"}
    res = subprocess.run([sys.executable, "setup.py", "--version"], cwd=ROOT, env=env, capture_output=True, text=True,
                         timeout=120)
    assert res.returncode != 0 and "DIFFKFC_LOCAL_VERSION must be a PEP 440 local version" in res.stderr


@pytest.fixture
def mismatched(monkeypatch):
    """The extension state as if ``_C`` recorded torch 2.99.0: loaded, but not usable."""
    monkeypatch.setattr(extension, "_recorded", lambda: "torch=2.99.0;cuda=none;archs=;cpu_arch=x86-64-v2;cxx=12;debug=0")
    monkeypatch.setattr(extension, "_library_path", lambda: "/nonexistent/diffkfc/_C.so")
    monkeypatch.setattr(extension, "_warned", False)
    monkeypatch.delenv("DIFFKFC_NO_EXT", raising=False)
    monkeypatch.delenv("DIFFKFC_REQUIRE_EXT", raising=False)
    monkeypatch.delenv("DIFFKFC_BACKEND", raising=False)

    def load_patched():
        state = extension.load()
        monkeypatch.setattr(extension, "_STATE", state)
        return state

    return load_patched


def _inputs():
    q = torch.randn(1, 1, 6, 4)
    return q, torch.ones(1, 6, dtype=torch.bool)


@needs_ext
def test_mismatch_warns_once_naming_both_versions_and_the_fix(mismatched):
    state = mismatched()
    assert not state.loaded and "2.99.0" in state.reason
    status = ops.extension_status()
    assert status["extension"] is False and "2.99.0" in status["extension_reason"]
    assert "cpp" not in ops.available_backends("cpu")
    q, valid = _inputs()
    with pytest.warns(extension.ExtensionWarning) as caught:
        out = ops.dilated_mask_attention(q, q, q, valid, 1)
    assert len(caught) == 1
    msg = str(caught[0].message)
    assert "torch 2.99.0" in msg and f"torch {torch.__version__}" in msg and "pip install --no-build-isolation" in msg
    torch.testing.assert_close(out, ops.reference.dilated_mask_attention(q, q, q, valid, 1))  # runs, on reference
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # once: no second warning
        ops.dilate_mask(valid, 1)
        ops.dilated_mask_attention(q, q, q, valid, 1)


@needs_ext
def test_require_ext_turns_the_mismatch_into_an_error(mismatched, monkeypatch):
    mismatched()
    monkeypatch.setenv("DIFFKFC_REQUIRE_EXT", "1")
    q, valid = _inputs()
    for _ in range(2):  # every use, not only the first
        with pytest.raises(RuntimeError, match=r"DIFFKFC_REQUIRE_EXT=1 .*torch 2\.99\.0.*rebuild"):
            ops.dilated_mask_attention(q, q, q, valid, 1)
    with pytest.raises(RuntimeError, match="DIFFKFC_REQUIRE_EXT=1"):
        ops.dct_smoothness(torch.randn(1, 6, 2), torch.tensor([[2]]), torch.randn(1, 1, 2), 1, 2)


def test_unloadable_library_names_the_recorded_versions(monkeypatch, tmp_path):
    """A ``_C`` that fails to load (e.g. undefined symbols of another torch): the reason
    names the torch it was built for (read from the file) and the running one."""
    lib = tmp_path / "_C.so"
    lib.write_bytes(b"\x7fELF junk\0diffkfc-build-info:torch=2.11.0+cu130;cuda=13000;archs=9.0;cpu_arch=x86-64-v2\0")
    monkeypatch.setattr(extension, "_library_path", lambda: str(lib))
    monkeypatch.delenv("DIFFKFC_NO_EXT", raising=False)
    real_import = __import__

    def failing_import(name, globals=None, locals=None, fromlist=(), level=0):
        if fromlist and "_C" in fromlist and level == 2:
            raise ImportError("undefined symbol: _ZN3c106detail14torchCheckFail")
        return real_import(name, globals, locals, fromlist, level)

    monkeypatch.setattr("builtins.__import__", failing_import)
    state = extension.load()
    assert not state.loaded and state.present
    assert "torch 2.11.0+cu130, CUDA 13.0" in state.reason and f"torch {torch.__version__}" in state.reason
    assert "undefined symbol" in state.reason and "rebuild" in state.reason


def test_missing_extension_is_quiet_unless_required(monkeypatch):
    monkeypatch.setattr(extension, "_STATE", extension._State(False, False, "diffkfc._C is not built", None))
    monkeypatch.setattr(extension, "_warned", False)
    monkeypatch.delenv("DIFFKFC_REQUIRE_EXT", raising=False)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        extension.check_use(torch.device("cpu"))
    assert ops.build_info() is None
    monkeypatch.setenv("DIFFKFC_REQUIRE_EXT", "1")
    with pytest.raises(RuntimeError, match="not built"):
        extension.check_use(torch.device("cpu"))
