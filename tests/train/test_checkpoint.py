"""Checkpoints: round trip, exact trees, and clear errors on corrupt or mismatched files."""
from __future__ import annotations

import json
import random
import shutil

import pytest
import torch

from diffkfc.model import DiffKFC, model_config
from diffkfc.model.checkpoint import (
    CONFIG_FILE,
    EMA_FILE,
    MODEL_FILE,
    load_checkpoint,
    load_optimizer_state,
    load_train_state,
    load_tree,
    save_checkpoint,
    save_tree,
)
from diffkfc.training.ema import EMA


@pytest.fixture
def ckpt(tmp_path):
    torch.manual_seed(0)
    net = DiffKFC(model_config("tiny", feature_dim=12))
    opt = torch.optim.Adam(net.parameters(), lr=1e-4)
    for p in net.parameters():
        p.grad = torch.randn_like(p)
    opt.step()
    ema = EMA(net, decay=0.5)
    with torch.no_grad():
        for p in net.parameters():
            p.add_(1.0)
    ema.update(net)
    rng = {"python": random.getstate(), "torch_cpu": torch.get_rng_state(), "sampler": {"epoch": 3, "offset": 7}}
    path = save_checkpoint(tmp_path / "ck", net, ema=ema.state_dict(), optimizer=opt, step=5, rng=rng,
                           extra_config={"mean": [0.0] * 12, "std": [1.0] * 12, "skeleton": "t2m",
                                         "text_encoder": "hash", "feature_dim": 12})
    return path, net, ema, opt, rng


def test_round_trip(ckpt):
    path, net, ema, opt, rng = ckpt
    assert sorted(p.name for p in path.iterdir()) == sorted(
        [CONFIG_FILE, MODEL_FILE, EMA_FILE, "optimizer.json", "optimizer.safetensors", "train_state.json",
         "train_state.safetensors"])
    loaded = load_checkpoint(path, use_ema=False)
    assert loaded.weights == "model" and loaded.config["step"] == 5 and loaded.config["skeleton"] == "t2m"
    for k, v in net.state_dict().items():
        assert torch.equal(loaded.model.state_dict()[k], v), k
    loaded = load_checkpoint(path)  # EMA by default
    assert loaded.weights == "ema" and not loaded.model.training
    for k, v in ema.state_dict().items():
        assert torch.equal(loaded.model.state_dict()[k], v), k
    state = load_optimizer_state(path)
    ref = opt.state_dict()
    assert state["param_groups"] == ref["param_groups"]
    for i, s in ref["state"].items():
        for name, t in s.items():
            assert torch.equal(state["state"][i][name], t)
    train_state = load_train_state(path)
    assert train_state["python"] == rng["python"]  # tuples come back as tuples
    assert torch.equal(train_state["torch_cpu"], rng["torch_cpu"])
    assert train_state["sampler"] == {"epoch": 3, "offset": 7}


def test_never_unpickles(ckpt, monkeypatch):
    import pickle

    def refuse(*a, **k):
        raise AssertionError("checkpoint loading must not unpickle")

    monkeypatch.setattr(torch, "load", refuse)
    monkeypatch.setattr(pickle, "load", refuse)
    monkeypatch.setattr(pickle, "loads", refuse)
    load_checkpoint(ckpt[0])
    load_optimizer_state(ckpt[0])


def test_tree_special_values(tmp_path):
    tree = {"a": (1, 2.5, None, "x"), 3: [float("inf"), float("nan")], "t": torch.arange(3)}
    save_tree(tmp_path, "s", tree)
    back = load_tree(tmp_path, "s")
    assert back["a"] == (1, 2.5, None, "x") and back[3][0] == float("inf") and back[3][1] != back[3][1]
    assert torch.equal(back["t"], torch.arange(3))


def _edit_config(path, fn):
    cfg = json.loads((path / CONFIG_FILE).read_text())
    fn(cfg)
    (path / CONFIG_FILE).write_text(json.dumps(cfg))


@pytest.mark.parametrize(
    "damage, names",
    [
        (lambda p: (p / MODEL_FILE).unlink(), MODEL_FILE),
        (lambda p: (p / CONFIG_FILE).unlink(), CONFIG_FILE),
        (lambda p: (p / CONFIG_FILE).write_text("{not json"), CONFIG_FILE),
        (lambda p: (p / EMA_FILE).write_bytes((p / EMA_FILE).read_bytes()[:100]), EMA_FILE),
        (lambda p: (p / EMA_FILE).write_bytes((p / EMA_FILE).read_bytes()[:-64]), EMA_FILE),
        (lambda p: (p / EMA_FILE).write_bytes(b"\x00" * 16), EMA_FILE),
        (lambda p: _edit_config(p, lambda c: c["model"].update(d_model=64)), EMA_FILE),  # shape mismatch
        (lambda p: _edit_config(p, lambda c: c["model"].update(feature_dim=13)), EMA_FILE),
        (lambda p: _edit_config(p, lambda c: c["model"].update(colour="red")), CONFIG_FILE),  # unknown key
        (lambda p: _edit_config(p, lambda c: c["model"].update(windows=[1, 2, 3])), CONFIG_FILE),
        (lambda p: _edit_config(p, lambda c: c.update(format="other")), CONFIG_FILE),
        (lambda p: _edit_config(p, lambda c: c.update(version=99)), CONFIG_FILE),
        (lambda p: _edit_config(p, lambda c: c.pop("model")), CONFIG_FILE),
    ],
    ids=["no-model", "no-config", "bad-json", "truncated-header", "truncated-data", "garbage", "shape",
         "feature-dim", "unknown-key", "bad-windows", "format", "version", "no-model-config"],
)
def test_corrupt_checkpoint_errors(ckpt, damage, names):
    path = ckpt[0]
    damage(path)
    use_ema = names != MODEL_FILE
    with pytest.raises(ValueError, match=names.replace(".", r"\.")):
        load_checkpoint(path, use_ema=use_ema)


def test_corrupt_optimizer_and_missing_dir(ckpt, tmp_path):
    path = ckpt[0]
    (path / "optimizer.safetensors").write_bytes(b"garbage")
    with pytest.raises(ValueError, match=r"optimizer\.safetensors"):
        load_optimizer_state(path)
    with pytest.raises(ValueError, match="nowhere"):
        load_checkpoint(tmp_path / "nowhere")


def test_save_is_atomic_replace(ckpt):
    path, net, *_ = ckpt
    save_checkpoint(path, net, step=6, extra_config={})
    assert load_checkpoint(path).config["step"] == 6
    assert not (path / EMA_FILE).exists()  # replaced as a whole, not merged
    assert [p.name for p in path.parent.iterdir()] == [path.name]  # no temporary leftovers


def test_inference_only_checkpoint(ckpt, tmp_path):
    """config.json + ema.safetensors alone (how the shipped model is stored) load and sample."""
    from diffkfc.model.checkpoint import is_checkpoint

    path = ckpt[0]
    only = tmp_path / "inference"
    only.mkdir()
    shutil.copy(path / CONFIG_FILE, only / CONFIG_FILE)
    shutil.copy(path / EMA_FILE, only / EMA_FILE)
    assert is_checkpoint(only) and not is_checkpoint(tmp_path)
    full, slim = load_checkpoint(path), load_checkpoint(only)
    assert slim.weights == "ema"
    for (name, a), (_, b) in zip(full.model.state_dict().items(), slim.model.state_dict().items()):
        assert torch.equal(a, b), name
