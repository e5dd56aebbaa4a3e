"""``--formats ...,html``: sampling runs write the viewer page over their output folder."""
from __future__ import annotations

import argparse
import json
import re

import pytest

from diffkfc.sampling import SampleSettings, Sampler
from diffkfc.sampling import jobs as J
from tests.sampling._helpers import reference_npz, write_checkpoint

FAST = SampleSettings(sampler="ddim", steps=2)


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    return write_checkpoint(tmp_path_factory.mktemp("ck") / "tiny")


def _jobs(tmp):
    reference_npz(tmp / "ref.npz")
    lines = [json.dumps({"id": "a", "text": "a person walks", "length": 20, "keyframes": "ref.npz:0,10,19", "seed": 1}),
             json.dumps({"id": "b", "text": "a person runs", "length": 16, "seed": 2}),
             json.dumps({"id": "c", "text": "bad", "length": -1})]
    (tmp / "jobs.jsonl").write_text("\n".join(lines) + "\n")
    return tmp / "jobs.jsonl"


def _data(page):
    html = page.read_text(encoding="utf-8")
    return json.loads(re.search(r'id="diffkfc-data">(.*?)</script>', html, re.S).group(1))


def test_formats_accept_html():
    assert J._check_formats(["html"]) == ("npz", "html")
    assert J._check_formats(["gif", "HTML"]) == ("npz", "gif", "html")
    with pytest.raises(ValueError, match="npz,bvh,gif,mp4,html, got htm"):
        J._check_formats(["htm"])
    assert set(J.output_paths(J.Path("o"), "x", ("npz", "html"))) == {"npz"}  # a page per folder, not per job


def test_run_jobs_writes_the_page(tmp_path, ckpt):
    sampler = Sampler.from_checkpoint(ckpt)
    out = tmp_path / "out"
    counts = J.run_jobs(sampler, _jobs(tmp_path), out, settings=FAST, formats=["npz", "html"], rank=0, world=1,
                        progress=False)
    assert counts == {"ok": 2, "skipped": 0, "error": 1}
    data = _data(out / "index.html")
    assert [m["id"] for m in data["motions"]] == ["a", "b"]
    assert data["motions"][0]["keyframes"] == [0, 10, 19] and data["motions"][1]["keyframes"] == []
    assert [f["id"] for f in data["failed"]] == ["c"] and data["failed"][0]["status"] == "error"
    assert all("index.html" not in r["files"] for r in J.read_manifest(out))
    (out / "index.html").unlink()
    counts = J.run_jobs(sampler, _jobs(tmp_path), out, settings=FAST, formats=["npz", "html"], rank=0, world=1,
                        progress=False)
    assert counts == {"ok": 0, "skipped": 2, "error": 1}  # html does not make a job incomplete
    assert [m["status"] for m in _data(out / "index.html")["motions"]] == ["skipped", "skipped"]


def test_no_page_without_motions(tmp_path, ckpt, capsys):
    sampler = Sampler.from_checkpoint(ckpt)
    (tmp_path / "jobs.jsonl").write_text(json.dumps({"id": "c", "text": "bad", "length": -1}) + "\n")
    counts = J.run_jobs(sampler, tmp_path / "jobs.jsonl", tmp_path / "out", settings=FAST, formats=["npz", "html"],
                        rank=0, world=1, progress=False)
    assert counts["error"] == 1 and not (tmp_path / "out" / "index.html").exists()
    assert "no viewer page" in capsys.readouterr().err


def test_sample_and_demo_commands(tmp_path, ckpt, capsys):
    from diffkfc.cli import demo, sample

    p = argparse.ArgumentParser()
    sample.add_arguments(p)
    out = tmp_path / "out"
    args = p.parse_args(["--jobs", str(_jobs(tmp_path)), "--checkpoint", str(ckpt), "--sampler", "ddim", "--steps", "2",
                         "--out", str(out), "--formats", "npz,html", "--quiet"])
    assert sample.run_from_args(args) == 1  # job c fails
    assert f"diffkfc sample: viewer {out / 'index.html'}" in capsys.readouterr().out
    p = argparse.ArgumentParser()
    demo.add_arguments(p)
    assert p.parse_args([]).formats == "npz,bvh,gif,html"
