"""`diffkfc sample` as a user meets it: run directories, length limits, recorded seeds (issue 11)."""
from __future__ import annotations

import json
import shutil
import time

import pytest

from diffkfc.cli import main
from diffkfc.io import load_motion_npz
from diffkfc.model.checkpoint import resolve_checkpoint
from diffkfc.sampling.jobs import read_manifest

from ._helpers import write_checkpoint

FAST = ["--sampler", "ddim", "--steps", "2", "--formats", "npz", "--quiet", "--device", "cpu"]


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    """A training run directory as `diffkfc train` leaves it: two checkpoints and a log."""
    run = tmp_path_factory.mktemp("run") / "small"
    write_checkpoint(run / "checkpoints" / "step-00000005", seed=0)
    write_checkpoint(run / "checkpoints" / "step-00000010", seed=1)
    (run / "log.jsonl").write_text("{}\n")
    return run


def test_sample_takes_a_run_directory(run_dir, tmp_path, capsys):
    assert resolve_checkpoint(run_dir) == run_dir / "checkpoints" / "step-00000010"  # the newest
    assert main(["sample", "--checkpoint", str(run_dir), "--text", "a person walks", "--length", "20",
                 "--seed", "3", "--out", str(tmp_path / "out"), *FAST]) == 0
    assert load_motion_npz(tmp_path / "out" / "sample.npz").length == 20


def test_cuda_graph_flag(run_dir, tmp_path, capsys):
    args = ["sample", "--checkpoint", str(run_dir), "--text", "a person walks", "--length", "20", *FAST]
    assert main([*args, "--cuda-graph", "on", "--out", str(tmp_path / "on")]) == 2  # FAST is --device cpu
    assert "--cuda-graph on" in capsys.readouterr().err and not (tmp_path / "on").exists()
    assert main([*args, "--cuda-graph", "off", "--seed", "1", "--out", str(tmp_path / "off")]) == 0


def test_precision_and_compile_flags_reach_the_sampler(run_dir):
    from diffkfc.cli.sample import load_sampler

    sampler = load_sampler(str(run_dir), device="cpu", precision="bf16-true", compile=True)
    assert sampler.precision == "bf16-true" and sampler.compile is True
    assert load_sampler(str(run_dir), device="cpu").compile is None


def test_missing_checkpoint_lists_what_was_looked_for(tmp_path, capsys):
    assert main(["sample", "--checkpoint", str(tmp_path), "--text", "a", "--out", str(tmp_path / "o"), *FAST]) == 2
    err = capsys.readouterr().err
    assert "--checkpoint" in err and "config.json" in err and "checkpoints/step-*" in err


def test_length_beyond_the_model_is_refused_before_work(run_dir, tmp_path, capsys):
    t0 = time.perf_counter()
    assert main(["sample", "--checkpoint", str(run_dir), "--text", "a", "--length", "100000",
                 "--out", str(tmp_path / "o"), *FAST]) == 2
    err = capsys.readouterr().err
    assert "100000" in err and "196" in err and "--max-length" in err
    assert time.perf_counter() - t0 < 20 and not (tmp_path / "o").exists()
    # a jobs line of 10^9 frames is an error of its own line, found before any sampling
    jobs = tmp_path / "jobs.jsonl"
    jobs.write_text(json.dumps({"id": "huge", "text": "a", "length": 10**9}) + "\n"
                    + json.dumps({"id": "ok", "text": "a", "length": 20, "seed": 1}) + "\n")
    t0 = time.perf_counter()
    assert main(["sample", "--checkpoint", str(run_dir), "--jobs", str(jobs), "--out", str(tmp_path / "j"), *FAST]) == 1
    recs = {r["id"]: r for r in read_manifest(tmp_path / "j")}
    assert recs["huge"]["status"] == "error" and "exceeds the model's maximum of 196" in recs["huge"]["message"]
    assert recs["ok"]["status"] == "ok" and recs["ok"]["seed"] == 1
    assert time.perf_counter() - t0 < 30
    # --max-length raises the limit deliberately
    assert main(["sample", "--checkpoint", str(run_dir), "--text", "a", "--length", "200", "--max-length", "200",
                 "--out", str(tmp_path / "long"), *FAST]) == 0


def test_random_seed_is_drawn_and_recorded(run_dir, tmp_path):
    seeds = []
    for k in range(2):
        out = tmp_path / f"o{k}"
        assert main(["sample", "--checkpoint", str(run_dir), "--text", "a person walks", "--length", "20",
                     "--out", str(out), *FAST]) == 0
        rec = load_motion_npz(out / "sample.npz")
        assert read_manifest(out)[-1]["seed"] == rec.seed
        seeds.append(rec.seed)
    assert seeds[0] != seeds[1]  # two calls, two motions
    # the recorded seed reproduces the motion
    again = tmp_path / "again"
    assert main(["sample", "--checkpoint", str(run_dir), "--text", "a person walks", "--length", "20",
                 "--seed", str(seeds[0]), "--out", str(again), *FAST]) == 0
    a, b = load_motion_npz(tmp_path / "o0" / "sample.npz"), load_motion_npz(again / "sample.npz")
    assert (a.features == b.features).all()
    shutil.rmtree(again)


def test_world_guidance_flags_reach_the_settings(run_dir, tmp_path, capsys):
    import argparse

    from diffkfc.cli.sample import add_arguments, settings_from_args
    from diffkfc.sampling import SampleSettings

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    d = SampleSettings()
    st = settings_from_args(parser.parse_args([]))
    assert (st.kf_guidance, st.kf_guidance_iters, st.kf_guidance_steps, st.kf_refine_iters, st.kf_guidance_smooth) == (
        d.kf_guidance, d.kf_guidance_iters, d.kf_guidance_steps, d.kf_refine_iters, d.kf_guidance_smooth)
    st = settings_from_args(parser.parse_args(["--kf-guidance", "0.5", "--kf-guidance-iters", "3",
                                               "--kf-guidance-steps", "10", "--kf-refine-iters", "0",
                                               "--kf-guidance-smooth", "0"]))
    assert (st.kf_guidance, st.kf_guidance_iters, st.kf_guidance_steps, st.kf_refine_iters, st.kf_guidance_smooth) == (
        0.5, 3, 10, 0, 0.0)
    assert main(["sample", "--checkpoint", str(run_dir), "--text", "a", "--length", "20", "--kf-guidance-iters", "-1",
                 "--out", str(tmp_path / "bad"), *FAST]) == 2
    assert "kf_guidance_iters" in capsys.readouterr().err and not (tmp_path / "bad").exists()
