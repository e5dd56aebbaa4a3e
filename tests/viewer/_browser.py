"""Headless Chromium for the viewer tests, through Playwright (no browser download).

The browser is the system's Chromium (Debian's ``chromium``; ``make install`` puts it
there where it can), or the executable named by ``DIFFKFC_CHROMIUM``. Where it or the
``playwright`` package is missing, :func:`chromium_or_skip` skips with that reason.
"""
from __future__ import annotations

import os
import shutil

import pytest

# The flags this machine needs: no network (closed here), no GPU: WebGL runs on SwiftShader.
FLAGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking",
         "--disable-component-update", "--disable-sync", "--enable-unsafe-swiftshader"]


def chromium_path() -> str | None:
    exe = os.environ.get("DIFFKFC_CHROMIUM")
    if exe:
        return exe if os.access(exe, os.X_OK) else None
    for name in ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable"):
        found = shutil.which(name)
        if found:
            return found
    return None


def chromium_or_skip() -> str:
    pytest.importorskip("playwright.sync_api", reason="the browser tests need playwright (pip install 'diffkfc[test]')")
    exe = chromium_path()
    if exe is None:
        pytest.skip("Chromium not found (apt-get install chromium, or set DIFFKFC_CHROMIUM to a Chromium/Chrome "
                    "executable); the viewer's browser tests need it")
    return exe
