"""The page's HTML: self-contained, data embedded intact, nothing in it can end a script early."""
from __future__ import annotations

import json
import re

import pytest

from diffkfc.viewer import PAGE, collect_motions, render_page, write_viewer
from diffkfc.viewer.page import _script_safe

from ._fixtures import sample_folder, write_motion


def _embedded(html: str) -> dict:
    m = re.search(r'<script type="application/json" id="diffkfc-data">(.*?)</script>', html, re.S)
    assert m, "no data element"
    return json.loads(m.group(1))


def test_self_contained(tmp_path):
    html = write_viewer(sample_folder(tmp_path / "run")).read_text(encoding="utf-8")
    # no external resource: every <script> is inline, the only <link> is the empty data: icon
    assert not re.search(r"<script[^>]*\bsrc=", html, re.I)
    assert re.findall(r"<link[^>]*>", html) == ['<link rel="icon" href="data:,">']
    assert not re.search(r"\bimport\s*\(|^\s*import\s", html, re.M), "ES module imports are blocked on file://"
    assert "var THREE=" in html and "OrbitControls" in html and "window.diffkfc" in html
    assert html.count("</script>") == 3  # data, three.js, viewer
    assert "/*@" not in html and "@DATA@" not in html and "@TITLE@" not in html


def test_data_round_trips_and_title(tmp_path):
    out = sample_folder(tmp_path / "run")
    path = write_viewer(out)
    assert path == out / PAGE
    html = path.read_text(encoding="utf-8")
    motions, failed = collect_motions(out)
    assert _embedded(html) == {"title": "diffkfc viewer: run", "motions": motions, "failed": failed}
    assert "<title>diffkfc viewer: run</title>" in html
    other = write_viewer(out, out=tmp_path / "elsewhere.html", title='a <b> & "c"')
    assert "<title>a &lt;b&gt; &amp; &quot;c&quot;</title>" in other.read_text(encoding="utf-8")


def test_hostile_text_stays_data(tmp_path):
    text = "</script><script>alert(1)</script><!-- é"
    write_motion(tmp_path, "x", text=text)
    html = write_viewer(tmp_path).read_text(encoding="utf-8")
    assert html.count("</script>") == 3
    assert _embedded(html)["motions"][0]["text"] == text


def test_script_safe():
    assert _script_safe('s = "</SCRIPT>"; t = "<!--";') == 's = "\\x3C/SCRIPT>"; t = "\\x3C!--";'
    assert _script_safe("a < b && c </ d") == "a < b && c </ d"


def test_render_page_needs_a_motion():
    with pytest.raises(ValueError, match="motions must hold at least one motion"):
        render_page([])


def test_vendored_three_and_licence():
    from importlib import resources

    vendor = resources.files("diffkfc.viewer").joinpath("vendor")
    licence = vendor.joinpath("LICENSE.three.txt").read_text(encoding="utf-8")
    assert "The MIT License" in licence and "three.js authors" in licence
    head = vendor.joinpath("three.viewer.min.js").read_text(encoding="utf-8")[:400]
    assert "three.js r187" in head and "MIT License" in head


def test_the_bundle_exports_what_the_viewer_uses():
    from importlib import resources

    root = resources.files("diffkfc.viewer")
    used = set(re.findall(r"\bTHREE\.(\w+)", root.joinpath("template/viewer.js").read_text(encoding="utf-8")))
    entry = root.joinpath("vendor/three-entry.js").read_text(encoding="utf-8")
    exported = set(re.findall(r"\b[A-Z]\w+\b", entry.split("export", 1)[1]))
    assert used and used <= exported, sorted(used - exported)
