"""``diffkfc eval`` end to end on a tiny random checkpoint and a synthetic dataset."""
from __future__ import annotations

import argparse
import json

import numpy as np
import pytest
import torch

from diffkfc.cli import eval as cli_eval
from diffkfc.metrics.evaluate import EvalConfig, evaluate
from tests.sampling._helpers import smooth_positions

SKELETON = "deepmimic"


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    from diffkfc.data import positions_to_features, write_motion_dir
    from diffkfc.data.humanml3d import _load_stat
    from diffkfc.model import DiffKFC, model_config
    from diffkfc.model.checkpoint import save_checkpoint

    root = tmp_path_factory.mktemp("eval")
    motions = {f"m{i}": positions_to_features(smooth_positions(44 + 4 * i, i), SKELETON) for i in range(5)}
    caps = {k: [f"a person walks forward number {i}"] for i, k in enumerate(motions)}
    data = write_motion_dir(root / "data", motions, caps, {"train": list(motions), "test": list(motions)[:4]},
                            SKELETON)
    torch.manual_seed(0)
    model = DiffKFC(model_config("tiny", feature_dim=215)).eval()
    mean, std = _load_stat(data, "Mean.npy"), _load_stat(data, "Std.npy")
    ck = save_checkpoint(root / "ck", model, step=0, extra_config={
        "mean": mean.tolist(), "std": std.tolist(), "skeleton": SKELETON, "text_encoder": "hash",
        "feature_dim": 215, "model_id": "tiny-eval"})
    return root, data, ck


def _args(data, ck, *extra):
    parser = argparse.ArgumentParser()
    cli_eval.add_arguments(parser)
    return parser.parse_args(["--checkpoint", str(ck), "--data", str(data), "--steps", "2", "--device", "cpu",
                              *extra])


def test_eval_table_all_modes(setup, tmp_path, capsys):
    root, data, ck = setup
    out, js = tmp_path / "table.md", tmp_path / "table.json"
    args = _args(data, ck, "--num-samples", "3", "--modes", "diffkfc,diffkfc-notg,inpaint,grad", "--repeats", "2",
                 "--samples-per-motion", "2", "--batch-size", "2", "--out", str(out), "--json", str(js),
                 "--evaluator", "none")
    assert cli_eval.run_from_args(args) == 0
    printed = capsys.readouterr().out
    for label in ("Real", "DiffKFC (w/ TG)", "DiffKFC (w/o TG)", "inpaint (MDM-inp)", "grad (MDM-grad)"):
        assert label in printed
    assert "n/a" in printed and "evaluator" in printed
    md = out.read_text()
    assert md.startswith("**diffkfc eval") and "| ADE ↓ | K-Err ↓ | K-Err (pose) ↓ | KS → |" in md
    data_json = json.loads(js.read_text())
    summary = data_json["summary"]
    for label in ("DiffKFC (w/ TG)", "grad (MDM-grad)"):
        for key in ("ade", "kerr", "ks", "skate", "div_joints"):
            assert summary[label][key]["n"] == 2 and np.isfinite(summary[label][key]["mean"]), (label, key)
        assert "fid" not in summary[label]
    assert summary["Real"]["ks"]["mean"] >= 0 and "ade" not in summary["Real"]
    # a random network is far from GT; the real motions are smooth
    assert summary["DiffKFC (w/ TG)"]["ks"]["mean"] > summary["Real"]["ks"]["mean"]


def test_eval_is_deterministic_and_uses_an_evaluator(setup):
    root, data, ck = setup

    class MeanPool:
        """A stand-in evaluator: mean features through a fixed projection."""

        def __init__(self):
            self.w = torch.randn(215, 8, generator=torch.Generator().manual_seed(0))

        def encode_text(self, texts):
            return torch.tensor([[float(len(t))] * 8 for t in texts])

        def encode_motion(self, features, lengths):
            m = (torch.arange(features.shape[1])[None] < lengths[:, None]).float()[..., None]
            return ((features * m).sum(1) / m.sum(1)) @ self.w

    cfg = EvalConfig(checkpoint=str(ck), data=str(data), steps=2, device="cpu", modes=("diffkfc",), num_samples=4)
    t1 = evaluate(cfg, evaluator=MeanPool(), log=lambda s: None)
    t2 = evaluate(cfg, evaluator=MeanPool(), log=lambda s: None)
    np.testing.assert_equal(t1.runs("DiffKFC (w/ TG)"), t2.runs("DiffKFC (w/ TG)"))
    run = t1.runs("DiffKFC (w/ TG)")[0]
    assert np.isfinite(run["fid"]) and run["fid"] > 0 and np.isfinite(run["diversity"])
    assert np.isnan(run["rp3"])  # fewer than 32 motions: no full R-Precision batch
    assert not any("n/a" in n for n in t1.notes)


def test_eval_uses_the_shipped_evaluator_by_default(setup, tmp_path):
    """--evaluator auto (the default): data of the shipped evaluator's skeleton gets FID /
    R-Precision / Diversity from it, with a note saying which evaluator scored them."""
    from diffkfc.metrics.evaluator import BUILTIN_NOTE

    root, data, ck = setup
    js = tmp_path / "t.json"
    table = evaluate(cli_eval.config_from_args(_args(data, ck, "--num-samples", "4", "--modes", "diffkfc",
                                                     "--json", str(js))), log=lambda s: None)
    run = table.runs("DiffKFC (w/ TG)")[0]
    assert np.isfinite(run["fid"]) and run["fid"] >= 0 and np.isfinite(run["diversity"])
    assert BUILTIN_NOTE in table.notes
    assert "fid" in json.loads(js.read_text())["summary"]["DiffKFC (w/ TG)"]


def test_eval_rejects_bad_config(setup):
    root, data, ck = setup
    with pytest.raises(ValueError, match="--modes"):
        cli_eval.config_from_args(_args(data, ck, "--modes", "diffkfc,mdm"))
    with pytest.raises(ValueError, match="--evaluator"):
        evaluate(cli_eval.config_from_args(_args(data, ck, "--evaluator", str(root))), log=lambda s: None)


def test_cli_main_wires_eval(setup, capsys):
    from diffkfc.cli import main

    root, data, ck = setup
    rc = main(["eval", "--checkpoint", str(ck), "--data", str(data), "--steps", "1", "--device", "cpu",
               "--modes", "inpaint", "--num-samples", "2"])
    assert rc == 0
    assert "inpaint (MDM-inp)" in capsys.readouterr().out
