"""The CPU wheel check (issue 13): sdist → wheel → fresh virtual environment → smoke test.

    python scripts/wheel_check.py      # or: make wheel-check; tests/test_wheel.py runs it

1. ``python -m build --sdist`` of the checkout (the sdist must carry everything a build needs);
2. the sdist is unpacked into ``build/wheel-check/src`` and a wheel built from it as
   ``scripts/build_wheel.sh`` does (``DIFFKFC_LOCAL_VERSION=auto``, portable ``x86-64-v2``);
3. a fresh virtual environment gets the wheel (``--no-deps``); torch and the other
   dependencies come from the running environment's site-packages through a path entry
   (as ``--system-site-packages`` would give the system's), so nothing is downloaded;
4. from a temporary directory (not the checkout): ``scripts/wheel_smoke.py`` (every CPU
   backend against the reference, ``build_info()``, the version) and
   ``diffkfc sample --text "a person walks" --length 40 --sampler ddim --steps 2``.

Cached in ``build/wheel-check/``: the unpacked sources keep their build directory, so the
compiler reruns only for changed files, and a wheel is reused while the sdist's files are
unchanged. ``DIFFKFC_WHEEL_CHECK_CACHE`` moves the cache.
"""
from __future__ import annotations

import fcntl
import hashlib
import os
import shutil
import subprocess
import sys
import sysconfig
import tarfile
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SMOKE = Path(__file__).resolve().parent / "wheel_smoke.py"
SAMPLE = ["sample", "--text", "a person walks", "--length", "40", "--sampler", "ddim", "--steps", "2",
          "--formats", "npz", "--seed", "0", "--quiet"]


def cache_dir() -> Path:
    return Path(os.environ.get("DIFFKFC_WHEEL_CHECK_CACHE", ROOT / "build" / "wheel-check"))


def expected_local() -> str:
    import torch

    return "cputorch" + ".".join(torch.__version__.split("+")[0].split(".")[:2])


def _run(cmd, *, log: list, timeout: float, **kw) -> subprocess.CompletedProcess:
    t0 = time.perf_counter()
    res = subprocess.run([str(c) for c in cmd], capture_output=True, text=True, timeout=timeout, **kw)
    log.append(f"$ {' '.join(map(str, cmd))}  ({time.perf_counter() - t0:.1f} s, rc {res.returncode})")
    if res.returncode != 0:
        raise RuntimeError(f"{log[-1]}\n--- stdout\n{res.stdout[-4000:]}\n--- stderr\n{res.stderr[-6000:]}")
    return res


def _clean_env(**extra) -> dict:
    env = {k: v for k, v in os.environ.items()
           if not k.startswith(("DIFFKFC_", "PYTHON")) and k not in ("TORCH_CUDA_ARCH_LIST", "VIRTUAL_ENV")}
    env.update(extra)
    return env


def build_sdist(work: Path, log: list) -> Path:
    out = work / "sdist"
    shutil.rmtree(out, ignore_errors=True)
    _run([sys.executable, "-m", "build", "--sdist", "--no-isolation", "--skip-dependency-check", "--outdir", out, ROOT],
         log=log, timeout=300, env=_clean_env(), cwd=ROOT)
    (sdist,) = out.glob("diffkfc-*.tar.gz")
    return sdist


def unpack(sdist: Path, work: Path) -> tuple[Path, str]:
    """The sdist's files in ``work/src`` (its ``build/`` kept), and a hash of their contents."""
    src = work / "src"
    src.mkdir(parents=True, exist_ok=True)
    for entry in src.iterdir():
        if entry.name != "build":
            shutil.rmtree(entry) if entry.is_dir() else entry.unlink()
    digest = hashlib.sha256()
    with tarfile.open(sdist) as tar:
        members = [m for m in tar.getmembers() if m.isfile()]
        for m in sorted(members, key=lambda m: m.name):
            rel = Path(*Path(m.name).parts[1:])  # drop diffkfc-0.1.0/
            data = tar.extractfile(m).read()
            digest.update(str(rel).encode() + b"\0" + data)
            dest = src / rel
            dest.parent.mkdir(parents=True, exist_ok=True)
            dest.write_bytes(data)
            os.utime(dest, (m.mtime, m.mtime))  # unchanged files keep their time: no recompile
    return src, digest.hexdigest()[:16]


def build_wheel(src: Path, key: str, work: Path, log: list) -> Path:
    out = work / "wheels" / key
    found = sorted(out.glob("diffkfc-*.whl"))
    if found:
        log.append(f"wheel cached for sources {key}: {found[0].name}")
        return found[0]
    shutil.rmtree(work / "wheels", ignore_errors=True)  # one cached wheel
    env = _clean_env(DIFFKFC_LOCAL_VERSION="auto", DIFFKFC_FORCE_CPU="1", MAX_JOBS=os.environ.get("MAX_JOBS", "2"))
    _run([sys.executable, "-m", "pip", "wheel", "--no-build-isolation", "--no-deps", "--no-index", "-w", out, src],
         log=log, timeout=900, env=env, cwd=src)
    (wheel,) = out.glob("diffkfc-*.whl")
    return wheel


def make_venv(wheel: Path, work: Path, log: list) -> Path:
    venv = work / "venv"
    shutil.rmtree(venv, ignore_errors=True)
    _run([sys.executable, "-m", "venv", "--without-pip", venv], log=log, timeout=120)
    py = venv / "bin" / "python"
    site = Path(_run([py, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"], log=log,
                     timeout=60).stdout.strip())
    # The dependencies (torch, numpy, ...) from the running environment, after the venv's own
    # site-packages: a plain path entry, so that environment's .pth files (e.g. the checkout's
    # editable install) are not processed.
    (site / "_diffkfc_check_deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    _run([sys.executable, "-m", "pip", "--python", py, "install", "--no-deps", "--no-index", "--quiet", wheel],
         log=log, timeout=300)
    return venv


def smoke(venv: Path, log: list) -> None:
    py = venv / "bin" / "python"
    with tempfile.TemporaryDirectory(prefix="diffkfc-wheel-") as tmp:
        env = _clean_env(TRITON_INTERPRET="1")
        res = _run([py, SMOKE, "--prefix", venv, "--local", expected_local()], log=log, timeout=600, env=env, cwd=tmp)
        log.append(res.stdout.strip())
        out = Path(tmp) / "sample"
        _run([venv / "bin" / "diffkfc", *SAMPLE, "--out", out], log=log, timeout=600, env=env, cwd=tmp)
        npz = sorted(out.rglob("*.npz"))
        if not npz:
            raise RuntimeError(f"diffkfc sample wrote no .npz into {out}: {sorted(p.name for p in out.rglob('*'))}")
        log.append(f"diffkfc sample wrote {[p.name for p in npz]}")


def main() -> int:
    work = cache_dir()
    work.mkdir(parents=True, exist_ok=True)
    log: list[str] = []
    t0 = time.perf_counter()
    lock = open(work / ".lock", "w")
    fcntl.flock(lock, fcntl.LOCK_EX)  # one check at a time per cache (parallel test runs wait)
    try:
        sdist = build_sdist(work, log)
        src, key = unpack(sdist, work)
        wheel = build_wheel(src, key, work, log)
        if f"+{expected_local()}-" not in wheel.name:
            raise RuntimeError(f"wheel {wheel.name} lacks the local version +{expected_local()}")
        venv = make_venv(wheel, work, log)
        smoke(venv, log)
    finally:
        lock.close()
        log.append(f"wheel check: {time.perf_counter() - t0:.1f} s")
        print("\n".join(log))
    print(f"sdist {sdist.name}, wheel {wheel.name}: OK")
    return 0


if __name__ == "__main__":
    sys.exit(main())
