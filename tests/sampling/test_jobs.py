"""Jobs: resume after a kill, manifest vs files, sharding under torchrun, bad lines, ids, CLI."""
from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np
import pytest

from diffkfc.io import load_motion_npz
from diffkfc.sampling import SampleSettings, Sampler
from diffkfc.testing import run_process_group
from diffkfc.sampling import jobs as J
from diffkfc.cli.sample import add_arguments, run_from_args
from diffkfc.sampling.references import load_reference, parse_keyframe_spec

from ._helpers import reference_npz, write_checkpoint

ROOT = Path(__file__).resolve().parents[2]
FAST = SampleSettings(sampler="ddim", steps=3, kf_scale=2.5, tg_scale=100.0)


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    return write_checkpoint(tmp_path_factory.mktemp("ck") / "tiny")


@pytest.fixture(scope="module")
def sampler(ckpt):
    return Sampler.from_checkpoint(ckpt)


def _jobs_file(tmp: Path, n: int = 6, extra: list[str] = ()) -> Path:
    reference_npz(tmp / "ref.npz")
    lines = []
    for i in range(n):
        job = {"id": f"job{i}", "text": f"a person walks {i}", "length": 20 + 3 * i, "seed": i}
        if i % 2 == 0:
            job["keyframes"] = "ref.npz:0,10,19"
        lines.append(json.dumps(job))
    path = tmp / "jobs.jsonl"
    path.write_text("\n".join([*lines, *extra]) + "\n")
    return path


def _outputs(out: Path) -> set[str]:
    return {p.name for p in out.glob("*.npz")}


def test_kill_and_resume(tmp_path, sampler):
    jobs = _jobs_file(tmp_path, 6, extra=['{"id": "bad/../x", "text": "a", "length": 5}', "not json",
                                          '{"id": "neg", "text": "a", "length": -3}',
                                          '{"id": "far", "text": "a", "length": 20, "keyframes": "ref.npz:0,50"}',
                                          '{"id": "nope", "text": "a", "length": 20, "keyframes": "missing.npz:0"}'])
    out = tmp_path / "out"
    written = []

    def bomb(job):
        written.append(job.id)
        if len(written) == 3:
            raise KeyboardInterrupt  # killed after 3 outputs

    with pytest.raises(KeyboardInterrupt):
        J.run_jobs(sampler, jobs, out, settings=FAST, formats=["npz", "bvh"], batch_size=2, rank=0, world=1,
                   progress=False, on_output=bomb, writers=0)  # written in this thread: exactly 3
    assert len(_outputs(out)) == 3
    mtimes = {p.name: p.stat().st_mtime_ns for p in out.glob("*.npz")}
    counts = J.run_jobs(sampler, jobs, out, settings=FAST, formats=["npz", "bvh"], batch_size=2, rank=0, world=1,
                        progress=False)
    assert counts == {"ok": 3, "skipped": 3, "error": 5}
    assert _outputs(out) == {f"job{i}.npz" for i in range(6)}
    assert {p.name: p.stat().st_mtime_ns for p in out.glob("*.npz") if p.name in mtimes} == mtimes  # not redone
    assert not list(out.glob(".*tmp*"))  # no temporary left behind
    # one process: only manifest.jsonl is left of the bookkeeping, and it holds the killed run's records too
    assert sorted(p.name for p in out.glob("manifest*")) == [J.MANIFEST]
    man = [json.loads(line) for line in (out / J.MANIFEST).read_text().splitlines()]
    assert len(man) == 11 and [m["line"] for m in man] == sorted(m["line"] for m in man)
    by = {m["id"]: m for m in man if m["id"]}
    for i in range(6):
        m = by[f"job{i}"]
        assert m["status"] in ("ok", "skipped") and sorted(m["files"]) == [f"job{i}.bvh", f"job{i}.npz"]
        assert all((out / f).is_file() for f in m["files"])
    errors = [m for m in man if m["status"] == "error"]
    msgs = " | ".join(m["message"] for m in errors)
    for want in ("not a safe file name", "JSON", "length must be an int >= 1", "beyond", "not found"):
        assert want in msgs, msgs
    rec = load_motion_npz(out / "job0.npz")
    assert rec.text == "a person walks 0" and list(rec.keyframe_idx) == [0, 10, 19] and rec.seed == 0
    assert rec.model_id == "tiny-test" and rec.settings["kf_scale"] == 2.5 and rec.joints.shape[0] == 20


@pytest.mark.parametrize("world", [False, True])
def test_output_independent_of_batch(tmp_path, sampler, world):
    """A job's motion does not depend on its batch (up to float reduction order), with and
    without the world-space keyframe solve."""
    jobs = _jobs_file(tmp_path, 4)
    a, b = tmp_path / "a", tmp_path / "b"
    st = FAST if world else FAST.replace(kf_guidance=0.0, kf_refine_iters=0)
    J.run_jobs(sampler, jobs, a, settings=st, batch_size=4, rank=0, world=1, progress=False)
    J.run_jobs(sampler, jobs, b, settings=st, batch_size=1, rank=0, world=1, progress=False)
    for i in range(4):
        fa, fb = load_motion_npz(a / f"job{i}.npz").features, load_motion_npz(b / f"job{i}.npz").features
        np.testing.assert_allclose(fa, fb, rtol=1e-4, atol=1e-5)


def test_writer_thread_and_processes_give_the_same_outputs(tmp_path, sampler):
    """Files written in the background thread, or in two writer processes, equal those
    written in line, and every job is recorded once; a bad ``writers`` is refused by name."""
    jobs = _jobs_file(tmp_path, 5)
    a, b, c = tmp_path / "a", tmp_path / "b", tmp_path / "c"
    seen, seen_c = [], []
    ca = J.run_jobs(sampler, jobs, a, settings=FAST, formats=["npz", "bvh"], batch_size=2, rank=0, world=1,
                    progress=False, writers=0)
    cb = J.run_jobs(sampler, jobs, b, settings=FAST, formats=["npz", "bvh"], batch_size=2, rank=0, world=1,
                    progress=False, writers=1, on_output=lambda j: seen.append(j.id))
    cc = J.run_jobs(sampler, jobs, c, settings=FAST, formats=["npz", "bvh"], batch_size=2, rank=0, world=1,
                    progress=False, writers=2, on_output=lambda j: seen_c.append(j.id))
    assert ca == cb == cc == {"ok": 5, "skipped": 0, "error": 0}
    assert sorted(seen) == sorted(seen_c) == [f"job{i}" for i in range(5)]
    for out in (b, c):
        for i in range(5):
            ra, ro = load_motion_npz(a / f"job{i}.npz"), load_motion_npz(out / f"job{i}.npz")
            np.testing.assert_array_equal(ra.features, ro.features)
            np.testing.assert_array_equal(ra.joints, ro.joints)
            assert (a / f"job{i}.bvh").read_text() == (out / f"job{i}.bvh").read_text()
        man = [json.loads(line) for line in (out / J.MANIFEST).read_text().splitlines()]
        assert sorted(m["id"] for m in man) == [f"job{i}" for i in range(5)]
    with pytest.raises(ValueError, match="writers"):
        J.run_jobs(sampler, jobs, tmp_path / "d", settings=FAST, rank=0, world=1, progress=False, writers=-1)
    assert not (tmp_path / "d").exists()  # refused before any work


def test_a_dead_writer_process_loses_no_job(tmp_path, sampler, monkeypatch, capsys):
    """A writer process that dies (e.g. killed for memory) breaks its pool: the jobs it held
    and every later one are written by the sampling process, said once; none is lost."""
    from concurrent.futures import Future
    from concurrent.futures.process import BrokenProcessPool

    class DyingPool:  # takes 2 jobs, then "dies": those fail, later submits are refused
        def __init__(self):
            self.taken = 0

        def submit(self, fn, *args):
            self.taken += 1
            if self.taken > 2:
                raise BrokenProcessPool("a child process terminated abruptly")
            fut = Future()
            fut.set_exception(BrokenProcessPool("a child process terminated abruptly"))
            return fut

        def shutdown(self, wait=True, **kw):
            pass

    monkeypatch.setattr(J, "_writer_pool", lambda writers: DyingPool())
    jobs = _jobs_file(tmp_path, 5)
    counts = J.run_jobs(sampler, jobs, tmp_path / "o", settings=FAST, formats=["npz", "bvh"], batch_size=2,
                        rank=0, world=1, progress=False, writers=4)
    assert counts == {"ok": 5, "skipped": 0, "error": 0}
    assert _outputs(tmp_path / "o") == {f"job{i}.npz" for i in range(5)}
    assert capsys.readouterr().err.count("a writer process died") == 1


def test_default_writers():
    """Worker processes only where they pay: BVH / gif / mp4 files for at least 16 jobs, and
    cores to spare (one left to the sampling loop, 8 at most)."""
    assert J.default_writers(100, ("npz",), cpus=16) == 1
    assert J.default_writers(100, ("npz", "bvh", "gif"), cpus=16) == 8
    assert J.default_writers(100, ("npz", "gif"), cpus=4) == 3
    assert J.default_writers(15, ("npz", "gif"), cpus=16) == 1
    assert J.default_writers(100, ("npz", "gif"), cpus=2) == 1


def test_default_writers_share_the_cores_among_local_ranks(monkeypatch):
    monkeypatch.setattr(J.os, "cpu_count", lambda: 32)
    monkeypatch.setenv("LOCAL_WORLD_SIZE", "8")  # 8 ranks on this machine: 4 cores each
    assert J.default_writers(100, ("npz", "gif")) == 3
    monkeypatch.delenv("LOCAL_WORLD_SIZE")
    assert J.default_writers(100, ("npz", "gif")) == 8


def test_torn_outputs_are_sampled_again(tmp_path, sampler, monkeypatch):
    """Outputs are written without an fsync each (one ``os.sync`` at the end), so a power
    loss may leave a torn file: its npz fails its zip CRC check, and a resumed run samples
    that job again; the intact ones are skipped."""
    synced = []
    monkeypatch.setattr(J.os, "sync", lambda: synced.append(1), raising=False)
    jobs = _jobs_file(tmp_path, 3)
    out = tmp_path / "out"
    J.run_jobs(sampler, jobs, out, settings=FAST, batch_size=2, rank=0, world=1, progress=False)
    assert synced == [1]
    torn = out / "job1.npz"
    data = bytearray(torn.read_bytes())
    data[len(data) // 2] ^= 0xFF  # one flipped byte in the middle of an array
    torn.write_bytes(bytes(data))
    counts = J.run_jobs(sampler, jobs, out, settings=FAST, batch_size=2, rank=0, world=1, progress=False)
    assert counts == {"ok": 1, "skipped": 2, "error": 0}
    assert load_motion_npz(torn).length == 23


def test_writer_errors_are_recorded(tmp_path, sampler, monkeypatch):
    jobs = _jobs_file(tmp_path, 3)

    def broken(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(J, "_write_outputs", broken)
    counts = J.run_jobs(sampler, jobs, tmp_path / "o", settings=FAST, batch_size=2, rank=0, world=1, progress=False)
    assert counts == {"ok": 0, "skipped": 0, "error": 3}
    man = [json.loads(line) for line in (tmp_path / "o" / J.MANIFEST).read_text().splitlines()]
    assert all("writing outputs: OSError: disk full" in m["message"] for m in man)


@pytest.mark.parametrize("bad", ["", "..", ".", "a/b", "/abs", "x\x00y", "../up", ".hidden", "sp ace"])
def test_job_ids_rejected(bad):
    with pytest.raises(ValueError, match="id"):
        J.validate_job_id(bad)
    assert J.validate_job_id("ok-1.v2_a") == "ok-1.v2_a"


def test_torchrun_shards_without_overlap(tmp_path, ckpt):
    jobs = _jobs_file(tmp_path, 5, extra=["{broken"])
    out = tmp_path / "out"
    env = dict(os.environ, PYTHONPATH=str(ROOT), OMP_NUM_THREADS="1")
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2", "--master_port=0",
           "-m", "diffkfc.cli.sample", "--jobs", str(jobs), "--out", str(out), "--checkpoint", str(ckpt),
           "--sampler", "ddim", "--steps", "2", "--no-progress", "--device", "cpu"]
    proc = run_process_group(cmd, env=env, timeout=240)
    assert proc.returncode in (0, 1), proc.stderr[-3000:]  # 1: the broken line is an error
    parts = [[json.loads(x) for x in (out / f"manifest.rank{r}.jsonl").read_text().splitlines()] for r in (0, 1)]
    lines = [sorted(m["line"] for m in p) for p in parts]
    assert set(lines[0]).isdisjoint(lines[1]) and sorted(lines[0] + lines[1]) == [1, 2, 3, 4, 5, 6]
    assert lines[0] == [1, 3, 5] and lines[1] == [2, 4, 6]  # rank r: lines i with i % 2 == r
    merged = [json.loads(x) for x in (out / J.MANIFEST).read_text().splitlines()]
    assert [m["line"] for m in merged] == [1, 2, 3, 4, 5, 6]
    assert _outputs(out) == {f"job{i}.npz" for i in range(5)}


def _args(*argv):
    p = argparse.ArgumentParser()
    add_arguments(p)
    return p.parse_args(list(argv))


def test_cli_single(tmp_path, ckpt):
    ref = reference_npz(tmp_path / "ref.npz")
    out = tmp_path / "out"
    rc = run_from_args(_args("--text", "a person jumps", "--length", "30", "--keyframes", f"{ref}:0,15,29",
                             "--checkpoint", str(ckpt), "--sampler", "ddim", "--steps", "3", "--out", str(out),
                             "--formats", "npz,bvh", "--seed", "4", "--id", "jump"))
    assert rc == 0 and (out / "jump.npz").is_file() and (out / "jump.bvh").is_file()
    assert sorted(p.name for p in out.iterdir()) == ["jump.bvh", "jump.npz", "manifest.jsonl"]
    rec = load_motion_npz(out / "jump.npz")
    assert rec.seed == 4 and list(rec.keyframe_idx) == [0, 15, 29] and rec.length == 30
    rc = run_from_args(_args("--text", "waves", "--keyframes", f"{ref}:", "--edit", "upper", "--length", "20",
                             "--checkpoint", str(ckpt), "--sampler", "ddim", "--steps", "2", "--out", str(out),
                             "--id", "edit", "--formats", "npz"))
    assert rc == 0 and load_motion_npz(out / "edit.npz").length == 20


@pytest.mark.parametrize("argv, exc, match", [
    (["--text", "", "--length", "30"], ValueError, "--text is empty"),
    (["--text", "walk", "--length", "-5"], ValueError, "--length"),
    (["--text", "walk", "--length", "30", "--keyframes", "REF:0,40"], ValueError, "beyond"),
    (["--text", "walk", "--length", "30", "--keyframes", "missing.npz:0"], FileNotFoundError, "missing.npz"),
    (["--text", "walk", "--length", "30", "--keyframes", "clip.txt:0"], ValueError, "npz or .bvh"),
    (["--text", "walk", "--length", "30", "--id", "../x"], ValueError, "--id"),
    (["--text", "walk", "--kf-scale", "nan"], ValueError, "kf_scale"),
])
def test_cli_bad_input(tmp_path, ckpt, argv, exc, match):
    ref = reference_npz(tmp_path / "ref.npz", length=35)
    argv = [a.replace("REF", str(ref)) for a in argv]
    with pytest.raises(exc, match=match):
        run_from_args(_args(*argv, "--checkpoint", str(ckpt), "--out", str(tmp_path / "o")))
    assert not list((tmp_path).glob("o/*.npz"))


@pytest.mark.parametrize("value", ["0", "two", "-3"])
def test_cli_bad_writers(tmp_path, ckpt, value):
    """``--writers`` takes an int >= 1 or auto; anything else is refused by name before any work."""
    jobs = _jobs_file(tmp_path, 2)
    with pytest.raises(ValueError, match="--writers"):
        run_from_args(_args("--jobs", str(jobs), "--writers", value, "--checkpoint", str(ckpt),
                            "--out", str(tmp_path / "o")))
    assert not (tmp_path / "o").exists()


def test_missing_default_checkpoint(tmp_path, monkeypatch):
    import diffkfc.cli.sample as C

    monkeypatch.setattr(C, "default_checkpoint", lambda: tmp_path / "nothing")
    with pytest.raises(FileNotFoundError, match="shipped model"):
        run_from_args(_args("--text", "walk", "--length", "20", "--out", str(tmp_path / "o")))


def test_keyframe_sources(tmp_path, sampler):
    ref = reference_npz(tmp_path / "ref.npz", length=40)
    spec = parse_keyframe_spec(f"{ref}:0,39")
    r = load_reference(spec, skeleton="deepmimic", mean=sampler.mean, std=sampler.std)
    assert r.length == 40 and r.features.shape == (40, 215)
    assert parse_keyframe_spec("dataset:walk_01:0,4").source == "walk_01"
    with pytest.raises(ValueError, match="not an integer"):
        parse_keyframe_spec("a.npz:0,x")
    # a BVH of another skeleton (t2m, 22 joints): clear error
    from diffkfc.data.skeleton import get_skeleton
    from diffkfc.io import positions_to_bvh

    t2m = get_skeleton("t2m")
    pos = np.zeros((5, 22, 3)) + np.cumsum(np.array([(0, 0.9, 0), *t2m.offsets[1:]]), 0) * 0  # placeholder
    for j, p in enumerate(t2m.parents):
        pos[:, j] = (pos[:, p] if p >= 0 else np.array([0, 0.9, 0])) + np.array(t2m.offsets[j])
    positions_to_bvh(pos, t2m, tmp_path / "t2m.bvh", fps=20.0)
    with pytest.raises(ValueError, match="22 joints"):
        load_reference(parse_keyframe_spec(f"{tmp_path / 't2m.bvh'}:0"), skeleton="deepmimic")
    # our own skeleton round-trips through BVH
    dm = get_skeleton("deepmimic")
    rec = load_motion_npz(ref)
    positions_to_bvh(np.asarray(rec.joints), dm, tmp_path / "dm.bvh", fps=20.0)
    rb = load_reference(parse_keyframe_spec(f"{tmp_path / 'dm.bvh'}:0"), skeleton="deepmimic", mean=sampler.mean,
                        std=sampler.std)
    assert rb.length == 39 and np.isfinite(rb.features).all()
    # unknown dataset clip
    from diffkfc.data.humanml3d import write_motion_dir

    root = tmp_path / "ds"
    feats = {"clip_a": np.asarray(rec.features)}
    write_motion_dir(root, feats, {"clip_a": ["a walk"]}, {"train": ["clip_a"]}, "deepmimic")
    ok = load_reference(parse_keyframe_spec("dataset:clip_a:0"), skeleton="deepmimic", data_root=root)
    assert ok.length == 40
    with pytest.raises(ValueError, match="unknown clip"):
        load_reference(parse_keyframe_spec("dataset:clip_b:0"), skeleton="deepmimic", data_root=root)


def test_graph_padding_aligns_the_decoder_tokens(monkeypatch):
    """With recorded loops a batch is padded so that its frames plus the decoder's two
    condition tokens fill whole 32-token buckets, never past the model's maximum length."""
    import types

    from diffkfc.sampling import sampler as S

    monkeypatch.setattr(S, "resolve_graph", lambda graph, device: True)
    fake = types.SimpleNamespace(graph=True, device="cuda", max_length=196)
    padded = {n: J._graph_padding(fake, n) for n in (1, 30, 31, 100, 126, 127, 190, 191, 196)}
    assert padded == {1: 30, 30: 30, 31: 62, 100: 126, 126: 126, 127: 158, 190: 190, 191: 196, 196: 196}
    monkeypatch.setattr(S, "resolve_graph", lambda graph, device: False)
    assert J._graph_padding(fake, 100) is None
