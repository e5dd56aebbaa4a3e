"""Every command the README shows, run as written in a temporary directory (issue 11 item 7).

The shell lines of the README's ``bash`` blocks that use the package (``diffkfc ...``,
``torchrun ... -m diffkfc ...``, and the ``echo`` that writes the jobs file) run in order,
in a fresh directory with ``HOME`` pointing there (so ``~/.cache/diffkfc/deepmimic`` is
built anew), each with tiny settings appended (argparse takes the last value of a flag:
``--max-steps 20000 ... --max-steps 2``). The Python quickstart runs too. Lines that set
up the environment (``pip``, ``make``, ``cmake``, ``bash scripts/...``) are what
``make test`` itself does and are skipped, as is installing torch from an index.
"""
from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
README = ROOT / "README.md"

# verb -> tiny settings appended to the README's command
TINY = {
    "train": "--preset tiny --text-encoder hash --max-steps 2 --batch-size 4 --save-every 2 --log-every 1",
    "sample": "--sampler ddim --steps 2 --formats npz --quiet",
    "eval": "--steps 2 --repeats 2 --crops 4 --modes diffkfc,none --device cpu",
    "convert": "",
}
SKIP = ("pip ", "make ", "cmake ", "bash ", "DIFFKFC_", "TORCH_", "python ", "git ")


def _blocks(lang: str) -> list[str]:
    return re.findall(rf"```{lang}\n(.*?)```", README.read_text(encoding="utf-8"), flags=re.S)


def _commands() -> list[str]:
    out = []
    for block in _blocks("bash"):
        joined = re.sub(r"\\\n\s*", " ", block)
        for line in joined.splitlines():
            line = re.sub(r"\s{2,}#.*$", "", line).strip()  # trailing comment
            if not line or line.startswith("#") or line.startswith(SKIP):
                continue
            out.append(line)
    return out


def _tiny(cmd: str) -> str:
    m = re.search(r"(?:^|-m )diffkfc (\w+)", cmd)
    if cmd.startswith("torchrun"):
        cmd = re.sub(r"--nproc_per_node=\d+", "--nproc_per_node=2", cmd)
    if m is None:
        return cmd
    if "--resume" in cmd:  # continue the tiny run two steps further
        return f"{cmd} --max-steps 4 --save-every 2 --log-every 1"
    return f"{cmd} {TINY.get(m.group(1), '')}".strip()


def _mocap_folder(tmp: Path) -> None:
    """What "Train on your own motion" starts from: a folder of BVH takes and captions."""
    from diffkfc.data.skeleton import get_skeleton
    from diffkfc.io import positions_to_bvh

    sk = get_skeleton("deepmimic")
    rng = np.random.default_rng(0)
    (tmp / "mocap").mkdir()
    for k, name in enumerate(("take1", "take2")):
        n = 150
        pos = np.zeros((n, sk.num_joints, 3))
        for j, p in enumerate(sk.parents):
            pos[:, j] = (pos[:, p] if p >= 0 else np.array([0, 0.95, 0])) + np.array(sk.offsets)[j]
        t = np.linspace(0, 4 * np.pi, n)[:, None, None]
        pos = pos + 0.04 * np.sin(t + rng.normal(size=(1, sk.num_joints, 3)))
        pos[:, :, 2] += np.linspace(0, 2.0 + k, n)[:, None]
        positions_to_bvh(pos, sk, tmp / "mocap" / f"{name}.bvh", fps=sk.fps)
    (tmp / "captions.csv").write_text("file,caption\ntake1,a person climbs onto a box\ntake2,a person walks\n")


def test_readme_python_quickstart():
    blocks = _blocks("python")
    assert blocks, "the README lost its Python quickstart"
    for code in blocks:
        exec(compile(code, "README.md", "exec"), {})


@pytest.mark.slow
def test_readme_commands_run_as_written(tmp_path):
    pytest.importorskip("pybullet_data")  # `diffkfc convert deepmimic` builds the data from pybullet's clips
    commands = _commands()
    assert any(c.startswith("diffkfc train") for c in commands) and any("--jobs" in c for c in commands)
    _mocap_folder(tmp_path)
    bindir = Path(sys.executable).parent
    env = dict(os.environ, HOME=str(tmp_path), PATH=f"{bindir}{os.pathsep}{os.environ.get('PATH', '')}",
               OMP_NUM_THREADS="1", HF_HUB_OFFLINE="1", PYTHONPATH=str(ROOT))
    if shutil.which("diffkfc", path=env["PATH"]) is None:
        pytest.skip("the diffkfc command is not installed (pip install -e .)")
    for cmd in commands:
        full = _tiny(cmd)
        res = subprocess.run(["bash", "-c", full], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=900)
        assert res.returncode == 0, f"README command failed: {full}\n{res.stdout[-2000:]}\n{res.stderr[-4000:]}"
    # what the commands promise
    assert (tmp_path / "runs/small/checkpoints").is_dir() and (tmp_path / "out/sample.npz").is_file()
    assert (tmp_path / "out/again/sample.npz").is_file() and (tmp_path / "out/jobs/walk.npz").is_file()
    assert (tmp_path / "runs/mine/checkpoints").is_dir()
    steps = sorted(p.name for p in (tmp_path / "runs/small/checkpoints").iterdir())
    assert steps[-1] == "step-00000004", steps  # --resume continued in runs/small
