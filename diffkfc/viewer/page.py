"""The viewer page: one self-contained ``index.html`` over the motions of a folder.

The page is the template ``template/index.html`` with its stylesheet, the vendored
three.js bundle (``vendor/three.viewer.min.js``, a classic script defining ``THREE``) and
the viewer script inlined, and the motion data (:mod:`diffkfc.viewer.motions`) embedded
as JSON in a ``<script type="application/json">`` element. Nothing is loaded from
elsewhere, so the file works offline, opened from ``file://`` (where Chromium blocks ES
module imports) or served by :func:`diffkfc.viewer.serve`.
"""
from __future__ import annotations

import json
import os
import re
from importlib import resources
from pathlib import Path

from diffkfc.io.atomic import atomic_write_text

from .motions import collect_motions

__all__ = ["PAGE", "render_page", "write_viewer"]

PAGE = "index.html"
_SLOTS = ("/*@STYLE@*/", "/*@THREE@*/", "/*@VIEWER@*/", "@DATA@", "@TITLE@")


def _asset(name: str) -> str:
    return resources.files("diffkfc.viewer").joinpath(name).read_text(encoding="utf-8")


def _script_safe(text: str) -> str:
    """Script text that cannot end (or nest in) the ``<script>`` element it is inlined in.

    Both sequences can occur in JavaScript only inside comments or string, template or
    regex literals, where ``\\x3C`` means ``<`` too.
    """
    return re.sub(r"<(/script|!--)", r"\\x3C\1", text, flags=re.IGNORECASE)


def _html_escape(text: str) -> str:
    return text.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;").replace('"', "&quot;")


def render_page(motions: list[dict], failed: list[dict] = (), *, title: str = "diffkfc viewer") -> str:
    """The page's HTML for ``motions`` / ``failed`` as :func:`~diffkfc.viewer.motions.collect_motions` gives them."""
    if not motions:
        raise ValueError("motions must hold at least one motion")
    data = json.dumps({"title": title, "motions": list(motions), "failed": list(failed)},
                      separators=(",", ":"), allow_nan=False)
    html = _asset("template/index.html")
    for slot in _SLOTS:
        if html.count(slot) != 1:  # a broken template must fail here, not in the browser
            raise RuntimeError(f"viewer template: slot {slot!r} occurs {html.count(slot)} times, expected once")
    parts = {
        "/*@STYLE@*/": _asset("template/viewer.css"),
        "/*@THREE@*/": _script_safe(_asset("vendor/three.viewer.min.js")),
        "/*@VIEWER@*/": _script_safe(_asset("template/viewer.js")),
        "@DATA@": data.replace("<", "\\u003c"),  # JSON string escape: no "</script>" inside
        "@TITLE@": _html_escape(title),
    }
    # one pass, so that no inserted text is searched for another slot
    out, pos = [], 0
    for start, slot in sorted((html.index(s), s) for s in _SLOTS):
        out += [html[pos:start], parts[slot]]
        pos = start + len(slot)
    out.append(html[pos:])
    return "".join(out)


def write_viewer(directory: str | os.PathLike, *, out: str | os.PathLike | None = None,
                 title: str | None = None) -> Path:
    """Write the viewer page over every motion ``.npz`` in ``directory``; returns its path.

    ``out`` defaults to ``directory/index.html``; ``title`` to ``"diffkfc viewer: <folder
    name>"``. The file is written atomically. Raises ``FileNotFoundError`` /
    ``NotADirectoryError`` for a bad ``directory`` and
    :class:`~diffkfc.viewer.motions.NoMotionsError` (a ``ValueError``) when it holds no
    motion file.
    """
    directory = Path(directory)
    motions, failed = collect_motions(directory)
    path = Path(out) if out is not None else directory / PAGE
    name = directory.resolve().name or str(directory)
    atomic_write_text(path, render_page(motions, failed, title=title or f"diffkfc viewer: {name}"))
    return path
