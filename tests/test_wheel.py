"""The CPU wheel and sdist, built, installed into a fresh virtual environment and run
(issue 13; ``scripts/wheel_check.py``). In ``make test``; about 40 s with the cache in
``build/wheel-check/`` warm (the compiler reruns only for changed kernel sources), a few
minutes cold. ``DIFFKFC_SKIP_WHEEL_CHECK=1`` skips it, saying so.
"""
from __future__ import annotations

import os
import shutil

import pytest


@pytest.mark.slow
def test_cpu_wheel_installs_into_a_fresh_venv_and_runs(repo_script):
    if os.environ.get("DIFFKFC_SKIP_WHEEL_CHECK") == "1":
        pytest.skip("DIFFKFC_SKIP_WHEEL_CHECK=1")
    missing = [tool for tool in ("g++",) if shutil.which(tool) is None]
    assert not missing, f"the wheel check needs {missing} (a C++ compiler builds the extension)"
    pytest.importorskip("build", reason="the sdist needs `build` (pip install build; in the test extra)")
    assert repo_script("scripts/wheel_check.py").main() == 0
