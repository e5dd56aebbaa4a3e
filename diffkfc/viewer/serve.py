"""A local HTTP server for a folder with a viewer page (``diffkfc view DIR --serve``).

The page works from ``file://`` too; serving it helps where a browser runs on another
machine than the files (through an SSH tunnel) or blocks local files. The server binds to
``127.0.0.1`` only, serves ``directory`` read-only and opens no browser.
"""
from __future__ import annotations

import functools
import os
from http.server import SimpleHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

__all__ = ["HOST", "make_server"]

HOST = "127.0.0.1"


class _QuietHandler(SimpleHTTPRequestHandler):
    def log_message(self, format, *args):  # noqa: A002 — the base class's name
        pass


def make_server(directory: str | os.PathLike, port: int = 8000) -> ThreadingHTTPServer:
    """A server for ``directory`` on ``127.0.0.1:port`` (``port=0``: any free port; read
    ``server.server_address``). Run it with ``serve_forever()``; stop it with
    ``shutdown()`` and ``server_close()``."""
    directory = Path(directory)
    if not directory.is_dir():
        raise NotADirectoryError(f"not a directory: {directory}")
    if isinstance(port, bool) or not isinstance(port, int) or not 0 <= port <= 65535:
        raise ValueError(f"port must be an int in [0, 65535], got {port!r}")
    handler = functools.partial(_QuietHandler, directory=str(directory))
    return ThreadingHTTPServer((HOST, port), handler)
