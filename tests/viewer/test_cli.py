"""``diffkfc view DIR [--serve]``."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import urllib.request
from pathlib import Path

import pytest

from diffkfc.cli import main
from diffkfc.viewer import make_server

from ._fixtures import sample_folder

ROOT = Path(__file__).resolve().parents[2]


def test_view_writes_the_page_and_prints_its_path(tmp_path, capsys):
    out = sample_folder(tmp_path / "run")
    assert main(["view", str(out)]) == 0
    assert capsys.readouterr().out.strip() == str(out / "index.html")
    assert "diffkfc viewer: run" in (out / "index.html").read_text(encoding="utf-8")
    assert main(["view", str(out), "--out", str(tmp_path / "p.html"), "--title", "mine"]) == 0
    assert "<title>mine</title>" in (tmp_path / "p.html").read_text(encoding="utf-8")


@pytest.mark.parametrize("make, match", [
    (lambda t: t / "missing", "DIR: no such directory"),
    (lambda t: (t / "f.txt").write_text("x") and t / "f.txt", "DIR: not a directory"),
    (lambda t: t, "DIR: .* holds no motions to view: no .npz files"),
])
def test_bad_dir_is_named(tmp_path, capsys, make, match):
    assert main(["view", str(make(tmp_path))]) == 2
    err = capsys.readouterr().err
    assert err.startswith("diffkfc view: error: DIR: ")
    import re

    assert re.search(match, err), err


def test_bad_port(tmp_path, capsys):
    out = sample_folder(tmp_path / "run")
    assert main(["view", str(out), "--serve", "--port", "70000"]) == 2
    assert "--port must lie in [0, 65535]" in capsys.readouterr().err
    assert not (out / "index.html").exists()


def test_server_binds_loopback_and_serves_the_folder(tmp_path):
    import threading

    out = sample_folder(tmp_path / "run")
    (out / "index.html").write_text("<p>page</p>")
    server = make_server(out, 0)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        host, port = server.server_address[:2]
        assert host == "127.0.0.1"
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/index.html", timeout=10) as r:
            assert r.read() == b"<p>page</p>"
    finally:
        server.shutdown()
        server.server_close()
    with pytest.raises(NotADirectoryError):
        make_server(out / "index.html")
    with pytest.raises(ValueError, match="port"):
        make_server(out, -1)


def test_serve_from_the_command_line(tmp_path):
    out = sample_folder(tmp_path / "run")
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    # a test run started in the background of a non-interactive shell ignores SIGINT, and a
    # child would inherit that (then Python installs no Ctrl-C handler): reset it in the child
    proc = subprocess.Popen([sys.executable, "-m", "diffkfc", "view", str(out), "--serve", "--port", "0"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT, env=env,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        assert proc.stdout.readline().strip() == str(out / "index.html")
        line = proc.stdout.readline()
        assert line.startswith(f"serving {out} on http://127.0.0.1:"), line + proc.stderr.read()
        url = line.split(" on ")[1].split()[0]
        assert url.endswith("/index.html")
        with urllib.request.urlopen(url, timeout=10) as r:
            assert b"window.diffkfc" in r.read()
    finally:
        proc.send_signal(signal.SIGINT)
        rc = proc.wait(timeout=20)
    assert rc == 0
