"""``diffkfc view DIR``: write ``DIR/index.html``, a browser viewer over DIR's motions.

Examples::

    diffkfc view out/demo                 # writes out/demo/index.html; open it in a browser
    diffkfc view out/demo --serve         # also serve DIR on http://127.0.0.1:8000/ (Ctrl-C stops)

DIR is a sampling output folder (``diffkfc sample`` / ``diffkfc demo``) or any folder of
our ``.npz`` motion files. The page works offline from ``file://``; see
:mod:`diffkfc.viewer`.
"""
from __future__ import annotations

import argparse
from pathlib import Path

__all__ = ["add_arguments", "run_from_args"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("dir", metavar="DIR", type=Path, help="folder of motion .npz files (e.g. out/demo)")
    parser.add_argument("--out", metavar="FILE", type=Path, help="page path (default DIR/index.html)")
    parser.add_argument("--title", help="page title (default: 'diffkfc viewer: <DIR name>')")
    parser.add_argument("--serve", action="store_true",
                        help="then serve DIR on http://127.0.0.1:PORT/ until Ctrl-C (opens no browser)")
    parser.add_argument("--port", type=int, default=8000, help="port for --serve (default 8000; 0 = any free port)")


def run_from_args(args: argparse.Namespace) -> int:
    from diffkfc.viewer import NoMotionsError, make_server, write_viewer

    if not 0 <= args.port <= 65535:
        raise ValueError(f"--port must lie in [0, 65535], got {args.port}")
    try:
        page = write_viewer(args.dir, out=args.out, title=args.title)
    except (FileNotFoundError, NoMotionsError) as e:
        raise type(e)(f"DIR: {e}") from None
    except NotADirectoryError as e:  # an OSError; the command reports ValueErrors
        raise ValueError(f"DIR: {e}") from None
    print(page)
    if not args.serve:
        return 0
    try:
        rel = page.resolve().relative_to(args.dir.resolve()).as_posix()
    except ValueError:
        raise ValueError(f"--serve serves DIR, but --out {page} lies outside it") from None
    server = make_server(args.dir, args.port)
    host, port = server.server_address[:2]
    print(f"serving {args.dir} on http://{host}:{port}/{rel} (Ctrl-C stops)", flush=True)
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        server.server_close()
    return 0
