"""Training: the loss goes down, resume is bitwise exact, DDP ranks agree, the CLI and the text cache."""
from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from diffkfc.model.checkpoint import load_checkpoint, load_optimizer_state, read_config
from diffkfc.cli.train import TrainConfig, add_arguments, config_from_args, train
from diffkfc.training.state import weights_digest

from .conftest import free_port, run_python, tiny_config

_TIMING = ("steps_per_s", "samples_per_s", "time")


def _log(out):
    return [json.loads(line) for line in (Path(out) / "log.jsonl").read_text().splitlines()]


def test_loss_goes_down_on_deepmimic(deepmimic_dir, tmp_path):
    cfg = tiny_config(deepmimic_dir, tmp_path / "run", max_steps=50, batch_size=8, log_every=10, save_every=50,
                      lr=1e-3, dataset_kwargs={"max_length": 64})
    ckpt = train(cfg)
    assert ckpt == tmp_path / "run" / "checkpoints" / "step-00000050"
    log = _log(cfg.out)
    assert [r["step"] for r in log] == [10, 20, 30, 40, 50]
    for r in log:
        assert {"step", "loss", "simple", "lr", "steps_per_s", "samples_per_s", "grad_norm"} <= set(r)
        assert r["lr"] == 1e-3 and r["samples_per_s"] == pytest.approx(8 * r["steps_per_s"])
    assert log[-1]["loss"] < 0.8 * log[0]["loss"], [r["loss"] for r in log]
    loaded = load_checkpoint(ckpt)
    config = loaded.config
    assert config["step"] == 50 and config["skeleton"] == "deepmimic" and config["text_encoder"] == "hash"
    assert config["feature_dim"] == 215 and len(config["mean"]) == len(config["std"]) == 215
    assert config["train"]["preset"] == "tiny" and config["model"]["feature_dim"] == 215
    assert (Path(deepmimic_dir) / "text_cache.safetensors").is_file()


def test_resume_is_bitwise_exact(tiny_data, tmp_path):
    """20 steps straight == 10 steps, then --resume for 10 more (through the CLI; the EMA
    folds every 3 steps, so one step is pending at the resume and the CLI restores ema_every)."""
    from diffkfc.cli import main

    straight = train(tiny_config(tiny_data, tmp_path / "a", max_steps=20, save_every=10, ema_every=3))
    first = train(tiny_config(tiny_data, tmp_path / "b", max_steps=10, save_every=10, ema_every=3))
    argv = ["train", "--data", str(tiny_data), "--out", str(tmp_path / "b"), "--preset", "tiny", "--text-encoder",
            "hash", "--batch-size", "4", "--max-steps", "20", "--save-every", "10", "--log-every", "5",
            "--resume", str(first.parent.parent)]  # a run directory: resumes from its newest checkpoint
    assert main(argv) == 0
    resumed = tmp_path / "b" / "checkpoints" / "step-00000020"
    for name in ("model.safetensors", "ema.safetensors", "optimizer.safetensors", "train_state.safetensors"):
        a, b = load_file(str(straight / name)), load_file(str(resumed / name))
        assert a.keys() == b.keys()
        for k in a:
            assert torch.equal(a[k], b[k]), f"{name}: {k} differs"
    assert load_optimizer_state(straight)["param_groups"] == load_optimizer_state(resumed)["param_groups"]
    strip = lambda rows: [{k: v for k, v in r.items() if k not in _TIMING} for r in rows]  # noqa: E731
    assert strip(_log(tmp_path / "a")) == strip(_log(tmp_path / "b"))


def test_data_loader_workers_do_not_change_results(tiny_data, tmp_path):
    a = train(tiny_config(tiny_data, tmp_path / "w0", max_steps=3, log_every=1))
    b = train(tiny_config(tiny_data, tmp_path / "w2", max_steps=3, log_every=1, num_workers=2))
    assert weights_digest(load_checkpoint(a, use_ema=False).model) == weights_digest(load_checkpoint(b, use_ema=False).model)


def test_compiled_training_matches_eager(tiny_data, tmp_path):
    """``compile`` goes through torch.compile (``aot_eager``: the traced forward and backward
    graphs run eagerly, no C++ build) and trains the same weights; checkpoints hold the bare
    network's keys."""
    a = train(tiny_config(tiny_data, tmp_path / "eager", max_steps=3, log_every=1))
    b = train(tiny_config(tiny_data, tmp_path / "compiled", max_steps=3, log_every=1, compile="aot_eager"))
    ma, mb = load_checkpoint(a, use_ema=False).model, load_checkpoint(b, use_ema=False).model
    assert ma.state_dict().keys() == mb.state_dict().keys()
    for (k, va), vb in zip(ma.state_dict().items(), mb.state_dict().values()):
        torch.testing.assert_close(va, vb, rtol=1e-4, atol=1e-5, msg=k)
    with pytest.raises(ValueError, match="compile"):
        TrainConfig(compile=True)
    with pytest.raises(ValueError, match="compile_mode"):
        TrainConfig(compile="inductor", compile_mode="fast")
    with pytest.raises(ValueError, match="compile_mode needs compile"):
        TrainConfig(compile_mode="reduce-overhead")


def test_compile_shapes_is_checked_and_static_raises_the_recompile_limit(tiny_data, tmp_path):
    """``compile_shapes``: one of auto / static / dynamic, only with ``compile``, and static only
    with ``length_bucket``; a static run raises Dynamo's recompile limit past the number of
    padded lengths the data can give (else the lengths past the eighth would run eagerly)."""
    import torch._dynamo.config as dynamo_config

    from diffkfc.data import MotionDataset
    from diffkfc.training.losses import padded_length_count

    with pytest.raises(ValueError, match="compile_shapes must be one of"):
        TrainConfig(compile="inductor", compile_shapes="fixed")
    with pytest.raises(ValueError, match="compile_shapes='static' needs compile"):
        TrainConfig(compile_shapes="static", length_bucket=32)
    with pytest.raises(ValueError, match="needs length_bucket"):
        TrainConfig(compile="inductor", compile_shapes="static")
    name = "recompile_limit" if hasattr(dynamo_config, "recompile_limit") else "cache_size_limit"
    before = getattr(dynamo_config, name)
    try:
        setattr(dynamo_config, name, 2)
        run = train(tiny_config(tiny_data, tmp_path / "static", max_steps=2, log_every=1, length_bucket=4,
                                compile="aot_eager", compile_shapes="static"))
        assert load_checkpoint(run, use_ema=False).model is not None
        max_length = int(MotionDataset(tiny_data, "train").max_length)
        assert getattr(dynamo_config, name) >= padded_length_count(max_length, 4) + 4 > 2
    finally:
        setattr(dynamo_config, name, before)


def test_length_buckets_train(tiny_data, tmp_path):
    """length_bucket pads batches to a multiple of its frames (masked out): the run trains and
    resumes exactly like any other (the padding is part of the deterministic batch)."""
    with pytest.raises(ValueError, match="length_bucket"):
        TrainConfig(length_bucket=-1)
    a = train(tiny_config(tiny_data, tmp_path / "a", max_steps=4, save_every=2, log_every=1, length_bucket=16))
    first = train(tiny_config(tiny_data, tmp_path / "b", max_steps=2, save_every=2, log_every=1, length_bucket=16))
    b = train(tiny_config(tiny_data, tmp_path / "b", max_steps=4, save_every=2, log_every=1, length_bucket=16,
                          resume=str(first)))
    digest = lambda run: weights_digest(load_checkpoint(run, use_ema=False).model)  # noqa: E731
    assert digest(a) == digest(b)


def test_torchrun_two_ranks_agree(tiny_data, tmp_path):
    data = shutil.copytree(tiny_data, tmp_path / "data")  # no text cache yet: rank 0 builds it
    for f in data.glob("text_cache*"):
        f.unlink()
    out = tmp_path / "ddp"
    cfg = tiny_config(data, out, max_steps=4, save_every=2, log_every=2, batch_size=2, device="cpu").to_dict()
    proc = run_python(["-m", "torch.distributed.run", "--nproc_per_node=2", f"--master_port={free_port()}",
                       "-m", "diffkfc.training.digest", json.dumps(cfg)], timeout=180)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    r0, r1 = (json.loads((out / f"rank{r}.json").read_text()) for r in (0, 1))
    assert r0["world_size"] == r1["world_size"] == 2 and r0["ddp"] == "DistributedDataParallel"
    assert r0["step"] == r1["step"] == 4
    assert r0["model"] == r1["model"] and r0["ema"] == r1["ema"]
    ckpt = out / "checkpoints" / "step-00000004"
    assert weights_digest(load_checkpoint(ckpt, use_ema=False).model) == r0["model"]
    log = _log(out)
    assert [r["step"] for r in log] == [2, 4]  # rank 0 only: one line per interval
    assert log[0]["samples_per_s"] == pytest.approx(4 * log[0]["steps_per_s"])  # 2 ranks x batch 2
    assert (data / "text_cache.safetensors").is_file()


def test_resume_errors(tiny_data, tmp_path):
    with pytest.raises(FileNotFoundError, match="looked for: .*checkpoints/step-"):
        train(tiny_config(tiny_data, tmp_path / "x", resume=str(tmp_path)))
    ckpt = train(tiny_config(tiny_data, tmp_path / "r", max_steps=2))
    with pytest.raises(ValueError, match="d_model"):
        train(tiny_config(tiny_data, tmp_path / "r", max_steps=4, resume=str(ckpt), model_overrides={"d_model": 16,
                                                                                                    "num_heads": 2}))
    # resuming at max_steps is a no-op returning the checkpoint
    assert train(tiny_config(tiny_data, tmp_path / "r", max_steps=2, resume=str(ckpt))) == ckpt


def test_cli_arguments_build_the_config():
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    default = config_from_args(parser.parse_args([]))
    assert default == TrainConfig()
    assert (default.lr, default.batch_size, default.grad_clip) == (1e-4, 64, 1.0)
    # defaults a user would pick: small for the ~40 embedded clips, the paper's size otherwise
    embedded = default.resolved()
    assert (embedded.preset, embedded.max_steps, embedded.out) == ("small", 30_000, "runs/diffkfc")
    own = TrainConfig(data="d").resolved()
    assert (own.preset, own.max_steps) == ("paper", 500_000)
    args = parser.parse_args(["--data", "d", "--preset", "small", "--batch-size", "8", "--max-steps", "7",
                              "--out", "o", "--resume", "r", "--no-ema-warmup", "--text-encoder", "hash"])
    cfg = config_from_args(args)
    assert (cfg.data, cfg.preset, cfg.batch_size, cfg.max_steps, cfg.out, cfg.resume, cfg.ema_warmup,
            cfg.text_encoder) == ("d", "small", 8, 7, "o", "r", False, "hash")
    with pytest.raises(SystemExit):
        parser.parse_args(["--preset", "huge"])
    with pytest.raises(ValueError, match="batch_size"):
        TrainConfig(batch_size=0)
    assert default.ema_every == 10 and config_from_args(parser.parse_args(["--ema-every", "1"])).ema_every == 1
    for bad in (0, -1, 2.5):
        with pytest.raises(ValueError, match="ema_every"):
            TrainConfig(ema_every=bad)


def test_text_cache_reused_and_never_clobbered(tiny_data, tmp_path, monkeypatch):
    from diffkfc.model import text as text_mod
    from diffkfc.model.text import HashEncoder, TextCache
    from diffkfc.training.text import ensure_text_cache

    root = shutil.copytree(tiny_data, tmp_path / "d")
    for f in root.glob("text_cache*"):
        f.unlink()
    caps = ["a person walks", "someone runs"]
    cache = ensure_text_cache(root, "hash", caps)
    assert cache.path == root / "text_cache.safetensors"
    assert torch.equal(cache.encode(caps), HashEncoder().encode(caps))

    def no_encoder(*a, **k):
        raise ImportError("no text-encoder package here")

    monkeypatch.setattr(text_mod, "make_text_encoder", no_encoder)
    assert ensure_text_cache(root, "hash", caps[:1]).path == root / "text_cache.safetensors"  # cached: no encoder
    monkeypatch.undo()
    # another encoder's cache is kept; that encoder's embeddings go beside it
    TextCache(caps, torch.ones(2, 384), name="minilm").save(root / "text_cache.safetensors")
    cache = ensure_text_cache(root, "hash", caps)
    assert cache.path == root / "text_cache.hash.safetensors"
    assert TextCache.load(root / "text_cache.safetensors").name == "minilm"
    assert ensure_text_cache(root, "minilm", caps).name == "minilm"  # carried cache used as is
    # a new caption extends this encoder's cache
    assert "a person jumps" in ensure_text_cache(root, "hash", caps + ["a person jumps"])


def test_rerun_without_resume_leaves_the_run_intact(tiny_data, tmp_path):
    run = tmp_path / "run"
    ckpt = train(tiny_config(tiny_data, run, max_steps=2))
    before = {p: p.read_bytes() for p in run.rglob("*") if p.is_file()}
    with pytest.raises(ValueError, match="--resume .*--overwrite"):
        train(tiny_config(tiny_data, run, max_steps=4))
    assert {p: p.read_bytes() for p in run.rglob("*") if p.is_file()} == before  # nothing lost
    # --overwrite starts anew: the old checkpoints go
    train(tiny_config(tiny_data, run, max_steps=1, save_every=1, overwrite=True))
    assert not ckpt.exists() and (run / "checkpoints" / "step-00000001").is_dir()


def test_resume_run_continues_in_that_run(tiny_data, tmp_path):
    tiny_data = shutil.copytree(tiny_data, tmp_path / "data")  # this test moves it
    run = tmp_path / "run"
    train(tiny_config(tiny_data, run, max_steps=2))
    # --resume RUN without --out continues in RUN, up to the new max_steps, and without --data
    # on the run's data set (not the embedded clips) with the run's augmentation
    resumed = tiny_config(tiny_data, None, max_steps=3, resume=str(run)).replace(data=None)
    assert (resumed.resolved().data, resumed.resolved().augment) == (str(tiny_data), "none")
    ckpt = train(resumed)
    assert ckpt == run / "checkpoints" / "step-00000003"
    assert read_config(ckpt)["train"]["data"] == str(tiny_data)
    # a run whose data set is gone: a clear error, not the embedded clips
    moved = tmp_path / "moved"
    tiny_data.rename(moved)
    try:
        with pytest.raises(ValueError, match="the run's data set .* is not a directory here; pass --data"):
            resumed.resolved()
    finally:
        moved.rename(tiny_data)
    steps = [json.loads(line)["step"] for line in (run / "log.jsonl").read_text().splitlines()]
    assert steps[-1] == 3 and steps == sorted(steps)


def test_cli_resume_goes_on_with_the_runs_settings(tiny_data, tmp_path):
    """`diffkfc train --resume RUN` without the run's options continues it as it was trained
    (batch size, lr, seed, keyframe rates, ...), not with the defaults; given options win."""
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    run = tmp_path / "run"
    first = config_from_args(parser.parse_args([
        "--data", str(tiny_data), "--out", str(run), "--preset", "tiny", "--text-encoder", "hash", "--batch-size", "3",
        "--lr", "3e-4", "--seed", "5", "--keyframe-rate", "0.2", "--no-ema-warmup", "--length-bucket", "16",
        "--group-by-length", "2", "--kf-world-weight", "0.5", "--max-steps", "2", "--save-every", "2", "--log-every", "1",
        "--ema-every", "4"]))
    train(first)
    resumed = config_from_args(parser.parse_args(["--resume", str(run), "--max-steps", "3"]))
    for name in ("batch_size", "lr", "seed", "keyframe_rate", "ema_warmup", "ema_every", "length_bucket",
                 "group_by_length", "loss_weights", "save_every", "log_every"):
        assert getattr(resumed, name) == getattr(first, name), name
    assert resumed.resolved().data == str(tiny_data)
    assert train(resumed) == run / "checkpoints" / "step-00000003"
    over = config_from_args(parser.parse_args(["--resume", str(run), "--lr", "1e-5", "--batch-size", "2"]))
    assert (over.lr, over.batch_size, over.seed) == (1e-5, 2, 5)
    # without --resume: the defaults
    assert config_from_args(parser.parse_args(["--data", "d"])).batch_size == TrainConfig().batch_size
    # a run saved before ema_every existed folded its EMA every step, and goes on so
    newest = run / "checkpoints" / "step-00000003" / "config.json"
    cfg = json.loads(newest.read_text())
    del cfg["train"]["ema_every"]
    newest.write_text(json.dumps(cfg))
    assert config_from_args(parser.parse_args(["--resume", str(run)])).ema_every == 1
    assert config_from_args(parser.parse_args(["--resume", str(run), "--ema-every", "5"])).ema_every == 5
