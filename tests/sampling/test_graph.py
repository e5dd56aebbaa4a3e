"""The graph-recordable sampling loop: no host reads inside it, replays that equal the eager loop.

On the CPU the recording is emulated (``graph="emulate"``: the recorded loop is re-run on
the static input buffers), which checks the part a CUDA graph cannot: that every input the
loop reads is refreshed before a replay. The CUDA test at the end records real graphs.
"""
from __future__ import annotations

import numpy as np
import pytest
import torch

from diffkfc.data import features_to_placement
from diffkfc.sampling import Sampler, SampleSettings
from diffkfc.sampling import graph as graph_mod
from diffkfc.sampling.graph import LoopGraphs, flatten_tensors, signature
from diffkfc.testing import no_host_reads

from ._helpers import D, SKELETON, encoder, smooth_positions, tiny_model

def _placed_sampler():
    from diffkfc.data.features import positions_to_features
    from diffkfc.data.skeleton import get_skeleton

    rng = np.random.default_rng(0)
    mean = rng.normal(size=D).astype(np.float32) * 0.01
    std = (np.abs(rng.normal(size=D)) * 0.05 + 0.05).astype(np.float32)
    feats = torch.from_numpy(positions_to_features(smooth_positions(40, seed=2), get_skeleton(SKELETON))).float()
    sampler = Sampler(tiny_model(0), text_encoder=encoder(), mean=mean, std=std, skeleton=SKELETON)
    return sampler, feats, torch.from_numpy(mean), torch.from_numpy(std)


def _keyframes(feats, mean, std, frames, b, n, shift=0.0):
    from diffkfc.model import Keyframes

    k = max(len(f) for f in frames)
    idx = torch.full((b, k), -1, dtype=torch.long)
    for i, f in enumerate(frames):
        idx[i, : len(f)] = torch.tensor(f)
    raw = feats[:n] + shift
    values = ((raw - mean) / std).expand(b, n, D).clone()
    place = features_to_placement(raw, SKELETON).expand(b, n, 5).clone()
    return Keyframes.from_indices(idx, values).with_placement(place)


SETTINGS = {
    "paper+text, ddpm": SampleSettings(sampler="ddpm", steps=6, kf_scale=2.5, text_scale=1.5, tg_scale=100.0,
                                       kf_guidance_iters=3, kf_refine_iters=2),
    "paper, ddim": SampleSettings(sampler="ddim", steps=5, kf_guidance_iters=3, kf_refine_iters=2),
    "inpaint": SampleSettings(sampler="ddpm", steps=5, mode="inpaint"),
    "grad": SampleSettings(sampler="ddim", steps=5, eta=0.5, mode="grad", grad_scale=10.0),
}


@pytest.fixture
def watched_replays(monkeypatch):
    """Every replay of a recorded loop runs under :func:`no_host_reads`."""
    replay = graph_mod._Recorded.replay

    def watched(self):
        with no_host_reads("the sampling loop"):
            return replay(self)

    monkeypatch.setattr(graph_mod._Recorded, "replay", watched)


@pytest.mark.parametrize("name", list(SETTINGS))
def test_recorded_loop_reads_nothing_back_and_equals_eager(name, watched_replays):
    sampler, feats, mean, std = _placed_sampler()
    st = SETTINGS[name]
    lengths = [36, 30, 24]
    kf = _keyframes(feats, mean, std, [[0, 12, 35], [5, 20], [10]], b=3, n=36)
    texts = ["a person walks", "a person turns", "a person waves"]
    eager = sampler.sample(texts, lengths, keyframes=kf, settings=st, seeds=[4, 5, 6], graph=False)
    rec = sampler.sample(texts, lengths, keyframes=kf, settings=st, seeds=[4, 5, 6], graph="emulate")
    torch.testing.assert_close(rec.features, eager.features, rtol=0, atol=0)
    assert sampler._graphs.recorded == 1


def test_a_replay_uses_the_new_call_s_inputs(watched_replays):
    """Same signature, different texts, keyframes (values, frames, placement) and seeds:
    the replay must give what the eager loop gives for the NEW inputs."""
    sampler, feats, mean, std = _placed_sampler()
    st = SETTINGS["paper+text, ddpm"]
    lengths = [36, 30]
    first = dict(texts=["a person walks", "a person turns"], seeds=[1, 2],
                 keyframes=_keyframes(feats, mean, std, [[0, 12, 35], [5, 20]], b=2, n=36))
    second = dict(texts=["a person jumps", "a person sits"], seeds=[7, 9],
                  keyframes=_keyframes(feats, mean, std, [[3, 17, 30], [8, 29]], b=2, n=36, shift=0.05))
    sampler.sample(first["texts"], lengths, keyframes=first["keyframes"], settings=st, seeds=first["seeds"],
                   graph="emulate")
    rec = sampler.sample(second["texts"], lengths, keyframes=second["keyframes"], settings=st,
                         seeds=second["seeds"], graph="emulate")
    assert sampler._graphs.recorded == 1 and sampler._graphs.replayed == 2
    eager = sampler.sample(second["texts"], lengths, keyframes=second["keyframes"], settings=st,
                           seeds=second["seeds"], graph=False)
    torch.testing.assert_close(rec.features, eager.features, rtol=0, atol=0)
    # other lengths (padding pattern), batch or settings: a new recording
    sampler.sample(second["texts"], [36, 36], keyframes=second["keyframes"], settings=st, seeds=[1, 2],
                   graph="emulate")
    sampler.sample(second["texts"], lengths, keyframes=second["keyframes"], settings=st.replace(tg_scale=50.0),
                   seeds=[1, 2], graph="emulate")
    assert sampler._graphs.recorded == 3


def test_jobs_share_recordings_across_lengths(tmp_path, watched_replays):
    """With recorded loops, jobs batches are padded to a multiple of 32 frames and keyframe
    counts rounded up to a power of two, so batches of similar lengths replay one graph; the
    motions equal the eager ones (up to float reduction order over the padding)."""
    import json

    from diffkfc.io import load_motion_npz
    from diffkfc.sampling import jobs as J

    from ._helpers import reference_npz

    sampler, *_ = _placed_sampler()
    reference_npz(tmp_path / "ref.npz")
    lines = []
    for i, (length, frames) in enumerate([(20, "0,10"), (22, "0,5,19"), (25, "3,12,20"), (27, "0,26")]):
        lines.append(json.dumps({"id": f"j{i}", "text": f"a person walks {i}", "length": length, "seed": i,
                                 "keyframes": f"ref.npz:{frames}"}))
    (tmp_path / "jobs.jsonl").write_text("\n".join(lines) + "\n")
    st = SampleSettings(sampler="ddim", steps=4, kf_guidance_iters=2, kf_refine_iters=1)
    sampler.graph = "emulate"
    J.run_jobs(sampler, tmp_path / "jobs.jsonl", tmp_path / "g", settings=st, batch_size=2, max_pad=2.0,
               rank=0, world=1, progress=False)
    assert sampler._graphs.recorded == 1 and sampler._graphs.replayed == 2  # [20, 22] and [25, 27] -> 32 frames
    sampler.graph = False
    J.run_jobs(sampler, tmp_path / "jobs.jsonl", tmp_path / "e", settings=st, batch_size=2, max_pad=2.0,
               rank=0, world=1, progress=False)
    for out in ("g", "e"):
        failed = [(r["id"], r["message"]) for r in J.read_manifest(tmp_path / out) if r["status"] != "ok"]
        assert not failed, (out, failed)
    for i in range(4):
        a, b = load_motion_npz(tmp_path / "g" / f"j{i}.npz"), load_motion_npz(tmp_path / "e" / f"j{i}.npz")
        assert a.features.shape == b.features.shape
        np.testing.assert_allclose(a.features, b.features, rtol=1e-4, atol=1e-4)


def test_pad_to_and_bucketed_targets_leave_rows_unchanged():
    sampler, feats, mean, std = _placed_sampler()
    st = SETTINGS["paper, ddim"]
    kf = _keyframes(feats, mean, std, [[0, 12, 29], [5, 20]], b=2, n=30)
    base = sampler.sample(["a", "b"], [30, 24], keyframes=kf, settings=st, seeds=[1, 2])
    padded = sampler.sample(["a", "b"], [30, 24], keyframes=kf, settings=st, seeds=[1, 2], pad_to=40)
    assert padded.features.shape[1] == 40 and bool((padded.features[:, 30:] == 0).all())
    torch.testing.assert_close(padded.features[:, :30], base.features, rtol=1e-4, atol=1e-4)
    with pytest.raises(ValueError, match="pad_to"):
        sampler.sample(["a"], [10], pad_to=0)


def test_eager_fallbacks_and_errors():
    sampler, feats, mean, std = _placed_sampler()
    with pytest.raises(ValueError, match="graph=True needs a CUDA device"):
        sampler.sample(["a person walks"], [20], graph=True)
    with pytest.raises(ValueError, match="graph must be"):
        Sampler(tiny_model(0), graph="yes")
    # a generator, exact TG and history run eagerly: nothing recorded
    st = SampleSettings(sampler="ddim", steps=3)
    sampler.sample(["a person walks"], [20], settings=st, generator=torch.Generator().manual_seed(0), graph="emulate")
    sampler.sample(["a person walks"], [20], settings=st.replace(return_history=True), seeds=1, graph="emulate")
    assert getattr(sampler, "_graphs", None) is None or sampler._graphs.recorded == 0


def test_loop_graphs_bookkeeping():
    calls = []

    def loop(st):
        calls.append(1)
        return st["a"] * 2 + st["b"][0]

    g = LoopGraphs("emulate", capacity=2)
    s1 = {"a": torch.ones(2), "b": (torch.zeros(2), None), "w": 3}
    torch.testing.assert_close(g.run("k", s1, loop), torch.full((2,), 2.0))
    out = g.run("k", {"a": torch.full((2,), 3.0), "b": (torch.ones(2), None), "w": 3}, loop)
    torch.testing.assert_close(out, torch.full((2,), 7.0))
    assert g.recorded == 1
    g.run("k", {"a": torch.ones(3), "b": (torch.zeros(3), None), "w": 3}, loop)  # new shape
    g.run("k", {"a": torch.ones(2), "b": (torch.zeros(2), None), "w": 4}, loop)  # new scalar leaf
    assert g.recorded == 3 and len(g) == 2
    assert len(flatten_tensors(s1)) == 2 and signature(s1) != signature({**s1, "w": 5})
    with pytest.raises(TypeError, match="cannot record an input of type"):
        signature({"x": object.__new__(type("Slotted", (), {"__slots__": ()}))})
    with pytest.raises(ValueError, match="backend must be"):
        LoopGraphs("cpu")


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
@pytest.mark.parametrize("precision", ["fp32", "bf16", "bf16-true"])
def test_cuda_graph_equals_eager(precision):
    sampler, feats, mean, std = _placed_sampler()
    sampler.model.cuda()
    st = SETTINGS["paper+text, ddpm"]
    lengths = [36, 30, 24]
    kf = _keyframes(feats, mean, std, [[0, 12, 35], [5, 20], [10]], b=3, n=36)
    texts = ["a person walks", "a person turns", "a person waves"]
    eager = sampler.sample(texts, lengths, keyframes=kf, settings=st, seeds=[4, 5, 6], graph=False,
                           precision=precision)
    for _ in range(2):  # record, then replay
        rec = sampler.sample(texts, lengths, keyframes=kf, settings=st, seeds=[4, 5, 6], graph=True,
                             precision=precision)
        tol = 1e-4 if precision == "fp32" else 2e-2
        torch.testing.assert_close(rec.features, eager.features, rtol=tol, atol=tol)
    assert sampler._graphs.recorded == 1 and sampler._graphs.replayed == 2


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
@pytest.mark.parametrize("fused_norm", ["0", "1"])
def test_fast_path_matches_the_reference_path_cuda(fused_norm, monkeypatch):
    """The path users get on a GPU (automatic backends, the loop as a CUDA graph) against
    the pure-PyTorch path (reference backend, fp32, eager) on the same seeds: within 1e-4 in
    fp32, within bf16 tolerance in both bf16 flavours; also with the fused add + LayerNorm
    kernels (DIFFKFC_FUSED_NORM=1)."""
    from diffkfc import ops

    monkeypatch.setenv("DIFFKFC_FUSED_NORM", fused_norm)

    sampler, feats, mean, std = _placed_sampler()
    sampler.model.cuda()
    lengths = [36, 30, 24]
    kf = _keyframes(feats, mean, std, [[0, 12, 35], [5, 20], [10]], b=3, n=36)
    texts = ["a person walks", "a person turns", "a person waves"]
    for name in ("paper+text, ddpm", "paper, ddim"):
        st = SETTINGS[name]
        with ops.backend("reference"):
            ref = sampler.sample(texts, lengths, keyframes=kf, settings=st, seeds=[4, 5, 6], graph=False,
                                 precision="fp32").features
        fast = sampler.sample(texts, lengths, keyframes=kf, settings=st, seeds=[4, 5, 6], graph=True,
                              precision="fp32").features
        err = float((fast - ref).abs().max())
        print(f"{name}: fast fp32 vs reference max abs {err:.2e} (|ref| max {float(ref.abs().max()):.2f})")
        assert err <= 1e-4 * max(1.0, float(ref.abs().max())), err
        for precision in ("bf16", "bf16-true"):
            out = sampler.sample(texts, lengths, keyframes=kf, settings=st, seeds=[4, 5, 6], graph=True,
                                 precision=precision).features
            rel = float((out - ref).norm() / ref.norm())
            print(f"{name}: {precision} vs reference relative error {rel:.2e}")
            assert rel < 0.05, (name, precision, rel)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
def test_auto_graph_records_a_signature_the_second_time():
    from diffkfc.sampling.sampler import resolve_graph

    assert resolve_graph(None, "cpu") is False and resolve_graph("auto", "cpu") is False
    sampler, feats, mean, std = _placed_sampler()
    sampler.model.cuda()
    assert resolve_graph(None, sampler.device) == "auto"
    st = SETTINGS["paper, ddim"]
    args = (["a person walks", "a person waves"], [36, 30])
    first = sampler.sample(*args, settings=st, seeds=[1, 2]).features
    assert getattr(sampler, "_graphs", None) is None  # a one-off call runs eagerly
    for i in range(2):
        out = sampler.sample(*args, settings=st, seeds=[1, 2]).features
        torch.testing.assert_close(out, first, rtol=2e-2, atol=2e-2)
        assert sampler._graphs.recorded == 1 and sampler._graphs.replayed == i + 1


def test_automatic_graphs_fall_back_to_eager_when_recording_fails(monkeypatch, capsys):
    """graph="auto" (the CUDA default): a signature whose recording fails (out of memory,
    an op that cannot be captured) samples eagerly, says so once, and is not retried;
    graph=True raises instead."""
    from diffkfc.sampling import sampler as sampler_mod

    sampler, feats, mean, std = _placed_sampler()
    st = SETTINGS["paper, ddim"]
    args = (["a person walks", "a person waves"], [36, 30])
    eager = sampler.sample(*args, settings=st, seeds=[1, 2], graph=False).features
    tries = []

    class Failing:
        def run(self, *a, **k):
            tries.append(1)
            raise RuntimeError("CUDA error: out of memory during capture")

    monkeypatch.setattr(sampler_mod, "resolve_graph", lambda graph, device: "auto" if graph is None else graph)
    monkeypatch.setattr(Sampler, "_loop_graphs", lambda self, backend: Failing())
    for _ in range(3):  # seen, then recording fails, then eager without a retry
        out = sampler.sample(*args, settings=st, seeds=[1, 2]).features
        torch.testing.assert_close(out, eager, rtol=0, atol=0)
    assert len(tries) == 1
    assert capsys.readouterr().err.count("samples eagerly") == 1
    with pytest.raises(RuntimeError, match="out of memory"):
        sampler.sample(*args, settings=st, seeds=[1, 2], graph=True)
