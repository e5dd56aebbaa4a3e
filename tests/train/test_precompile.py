"""``compile_workers``: static graphs compiled ahead, side by side, then read back by the run."""
from __future__ import annotations

from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from diffkfc.training import TrainConfig
from diffkfc.training.precompile import padded_lengths, precompile, probe_batch

from .conftest import tiny_config


def test_padded_lengths_cover_every_batch_the_data_gives(tiny_data):
    """Every padded length of a batch of random crops is among ``padded_lengths`` (with
    HumanML3D's own crops and with uniform crops at random speeds), and each is reached."""
    from diffkfc.data import MotionDataset, collate_motions

    for options in ({}, {"crop": "uniform", "speed": (0.8, 1.25)}):
        ds = MotionDataset(tiny_data, "train", max_length=64, seed=0, **options)
        listed = padded_lengths(ds, 16, 2)
        assert listed == sorted(set(listed), reverse=True) and all(n <= 64 for n in listed)
        seen = set()
        g = torch.Generator().manual_seed(0)
        for _ in range(200):
            idx = torch.randint(len(ds), (int(torch.randint(1, 4, (1,), generator=g)),), generator=g).tolist()
            n = collate_motions([ds[i] for i in idx], pad_multiple=16, max_frames=64, pad_offset=2).features.shape[1]
            seen.add(int(n))
        assert seen <= set(listed), (seen, listed)
        assert max(seen) == listed[0]


def test_probe_batch_has_the_shapes_of_a_batch_of_that_length(tiny_data):
    from diffkfc.data import MotionDataset

    ds = MotionDataset(tiny_data, "train")
    for n in (30, 62):
        b = probe_batch(ds, 9, n)
        assert b.features.shape == (9, n, ds.feature_dim) and b.mask.shape == (9, n)
        assert int(b.lengths.max()) <= n and torch.equal(b.mask.sum(1), b.lengths)
        assert len(b.texts) == 9


def test_compile_workers_is_checked(tiny_data):
    from diffkfc.cli.train import add_arguments, config_from_args
    import argparse

    with pytest.raises(ValueError, match="compile_workers must be an int >= 0"):
        TrainConfig(compile="inductor", compile_shapes="static", length_bucket=32, compile_workers=-1)
    with pytest.raises(ValueError, match="compile_workers=2 needs compile_shapes='static'"):
        TrainConfig(compile="inductor", length_bucket=32, compile_workers=2)
    with pytest.raises(ValueError, match="workers must be an int >= 1"):
        precompile(TrainConfig(), [62], 0)
    p = argparse.ArgumentParser()
    add_arguments(p)
    cfg = config_from_args(p.parse_args(["--compile", "--compile-shapes", "static", "--length-bucket", "32",
                                         "--compile-workers", "3"]))
    assert (cfg.compile_shapes, cfg.compile_workers) == ("static", 3)


def test_auto_workers_one_per_length_up_to_half_the_cores():
    from diffkfc.training.precompile import auto_workers

    assert auto_workers("inductor", 6, cpus=16) == 6
    assert auto_workers("inductor", 7, cpus=8) == 4
    assert auto_workers("inductor", 6, cpus=2) == 0  # one worker would only compile serially
    assert auto_workers("inductor", 1, cpus=16) == 0
    assert auto_workers("aot_eager", 6, cpus=16) == 0  # no on-disk cache to fill
    assert auto_workers("inductor", 6, cpus=16, distributed=True) == 0
    assert TrainConfig().compile_workers is None


def test_a_failed_worker_raises_with_its_output(tmp_path):
    cfg = TrainConfig(data=str(tmp_path / "missing"), out=str(tmp_path / "run"), preset="tiny", text_encoder="hash",
                      compile="inductor", compile_shapes="static", length_bucket=32, compile_workers=1, max_steps=1)
    with pytest.raises(RuntimeError, match=r"(?s)worker 0/1 \(lengths \[62\]\) exited with 1.*missing"):
        precompile(cfg, [62], 1)


_RUN = """
import json, logging, sys
logging.basicConfig(level=logging.INFO)
from torch._dynamo.utils import counters
from diffkfc.training import TrainConfig, train
path = train(TrainConfig(**json.loads(sys.argv[1])))
print(json.dumps({"checkpoint": str(path), "inductor": dict(counters["inductor"])}))
"""


@pytest.mark.slow
def test_workers_fill_the_cache_and_leave_the_run_unchanged(tiny_data, tmp_path):
    """Two workers compile the run's two padded lengths; the run then reads every graph from
    Inductor's cache (hits, no miss), and its weights are bitwise those of the same run
    without workers (which reads the same cache). The runs are processes of their own, as
    ``diffkfc train`` is: in pytest's process a graph's cache key differs from a worker's
    (pickle names ``torch.contiguous_format`` after the first module holding ``torch``, here
    ``tests.conftest``)."""
    import json

    from .conftest import run_python

    env = {"TORCHINDUCTOR_CACHE_DIR": str(tmp_path / "cache")}
    kw = dict(max_steps=3, log_every=1, save_every=3, length_bucket=32, batch_size=2, compile="inductor",
              compile_shapes="static", dataset_kwargs={"max_length": 64})
    runs = []
    for name, workers in (("a", 2), ("b", 0)):
        cfg = tiny_config(tiny_data, tmp_path / name, compile_workers=workers, **kw)
        done = run_python(["-c", _RUN, json.dumps(cfg.to_dict())], timeout=900, env=env)
        assert done.returncode == 0, done.stderr[-3000:]
        assert ("compiled 2 padded lengths [64, 62] with 2 workers" in done.stderr) == (workers == 2), done.stderr[-3000:]
        runs.append(json.loads(done.stdout.strip().splitlines()[-1]))
    hits = runs[0]["inductor"]
    assert hits.get("fxgraph_cache_miss", 0) == 0 and hits.get("fxgraph_cache_hit", 0) >= 2, hits
    a, b = (Path(r["checkpoint"]) for r in runs)
    for name in ("model.safetensors", "ema.safetensors"):
        x, y = load_file(str(a / name)), load_file(str(b / name))
        assert x.keys() == y.keys() and all(torch.equal(x[k], y[k]) for k in x), name
