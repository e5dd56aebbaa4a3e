"""The shipped model and the two user-facing entry points built on it: `diffkfc sample`
with its default checkpoint, and `diffkfc demo` (what `make demo` runs)."""
import json

import numpy as np

from diffkfc.cli import main
from diffkfc.io import load_motion_npz
from diffkfc.model.checkpoint import is_checkpoint, load_checkpoint
from diffkfc.cli.sample import default_checkpoint


def test_shipped_checkpoint_loads():
    path = default_checkpoint()
    assert is_checkpoint(path), f"the shipped model is missing at {path}"
    ck = load_checkpoint(path)
    assert ck.weights == "ema" and ck.config["skeleton"] == "deepmimic"
    assert ck.model.config.feature_dim == len(ck.config["mean"]) == len(ck.config["std"])


def test_sample_cli_with_default_checkpoint(deepmimic_dir, tmp_path):
    out = tmp_path / "out"
    rc = main(["sample", "--text", "a person walks forward", "--length", "48", "--keyframes",
               "dataset:walker_0walk_forward:0,20,47", "--data-root", str(deepmimic_dir), "--sampler", "ddim",
               "--steps", "4", "--formats", "npz,bvh", "--id", "walk", "--out", str(out), "--device", "cpu"])
    assert rc == 0
    rec = load_motion_npz(out / "walk.npz")
    assert np.asarray(rec.joints).shape == (48, 18, 3) and np.isfinite(rec.joints).all()
    assert list(rec.keyframe_idx) == [0, 20, 47] and rec.text == "a person walks forward"
    assert (out / "walk.bvh").read_text().startswith("HIERARCHY")


def test_demo_writes_every_output(deepmimic_dir, tmp_path):
    out = tmp_path / "demo"
    rc = main(["demo", "--out", str(out), "--data-root", str(deepmimic_dir), "--steps", "2", "--length", "40",
               "--device", "cpu", "--formats", "npz,bvh"])
    assert rc == 0
    manifest = [json.loads(line) for line in (out / "manifest.jsonl").read_text().splitlines()]
    assert len(manifest) == 4 and all(r["status"] == "ok" for r in manifest)
    for rec in manifest:
        assert (out / f"{rec['id']}.npz").is_file() and (out / f"{rec['id']}.bvh").is_file()
