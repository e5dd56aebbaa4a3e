"""The whole training step as one CUDA graph per batch shape (``--step-graphs``).

On the CPU: the input walk that pairs a step's tensors with their recorded copies, the
keys, and the settings' errors. On a GPU: recorded steps give the eager steps' losses and
weights (two batch shapes, dropout on, several replays of each); a step that cannot be
recorded runs eagerly with a warning, drawing what eager steps draw even after dropout ran in
the failed capture; another thread's pinned-memory work (a data loader's) does not invalidate
a recording.
"""
from __future__ import annotations

import copy

import pytest
import torch

from diffkfc.data import MotionBatch, get_skeleton
from diffkfc.diffusion import NoiseSchedule
from diffkfc.model import DiffKFC, model_config
from diffkfc.model.keyframes import Keyframes
from diffkfc.testing import HAS_CUDA
from diffkfc.training import TrainConfig
from diffkfc.training.data import seed_globals, step_generator, step_seed
from diffkfc.training.ema import EMA
from diffkfc.training.graphs import StepGraphs, check_step_graphs, tensor_leaves
from diffkfc.training.loop import TrainStep
from diffkfc.training.losses import TrainingDraws


def _draws(b=2, n=5, d=3, placement=False):
    x0 = torch.randn(b, n, d)
    kf = Keyframes._derived(torch.rand(b, n) < 0.5, x0)
    keep = torch.rand(b, n) < 0.5 if placement else None
    return x0, TrainingDraws(kf, keep, torch.zeros(b, dtype=torch.bool), torch.ones(b, dtype=torch.bool),
                             torch.zeros(b, dtype=torch.long), torch.randn(b, n, d))


def test_leaves_pair_up_with_a_deep_copy_and_keep_aliasing():
    x0, draws = _draws()
    inputs = (x0, torch.ones(2, 5, dtype=torch.bool), torch.randn(2, 4), draws)
    leaves = tensor_leaves(inputs)
    # x0 is the keyframes' values too: listed once, at its first place
    assert sum(t is x0 for t in leaves) == 1 and leaves[0] is x0
    assert len(leaves) == 3 + 5  # x0, pad, text; the keyframe mask, drop_kf, drop_txt, t, noise
    static = copy.deepcopy(inputs)
    s_leaves = tensor_leaves(static)
    assert [t.shape for t in s_leaves] == [t.shape for t in leaves]
    assert static[3].keyframes.values is static[0]  # the aliasing survives the copy
    for s in s_leaves:
        s.zero_()
    torch._foreach_copy_(s_leaves, leaves)
    assert all(torch.equal(a, b) for a, b in zip(s_leaves, leaves))
    assert torch.equal(static[3].noise, draws.noise) and torch.equal(static[3].keyframes.mask, draws.keyframes.mask)


def test_keys_tell_shapes_and_missing_parts_apart():
    g = StepGraphs()
    x0, draws = _draws()
    base = g.key((x0, draws))
    assert g.key(copy.deepcopy((x0, draws))) == base  # values don't matter
    # the keyframe values no longer the features: one leaf more, another key (leaves pair up by position)
    assert g.key((x0.clone(), draws)) != base
    x1, draws1 = _draws(n=6)
    assert g.key((x1, draws1)) != base
    x2, draws2 = _draws(placement=True)
    assert g.key((x2, draws2)) != base  # keep_placement given, not None


def test_settings_errors_name_the_setting():
    with pytest.raises(ValueError, match="CUDA device"):
        check_step_graphs(torch.device("cpu"))
    with pytest.raises(ValueError, match="several processes"):
        check_step_graphs(torch.device("cuda"), distributed=True)
    with pytest.raises(ValueError, match="reduce-overhead"):
        check_step_graphs(torch.device("cuda"), compile_mode="reduce-overhead")
    with pytest.raises(ValueError, match="step_graphs"):
        TrainConfig(step_graphs=True, compile="inductor", compile_mode="reduce-overhead")
    with pytest.raises(ValueError, match="step_graphs must be a bool"):
        TrainConfig(step_graphs="yes")
    with pytest.raises(ValueError, match="warmup"):
        StepGraphs(warmup=0)
    with pytest.raises(ValueError, match="max_graphs"):
        StepGraphs(max_graphs=0)


def test_cli_flag_reaches_the_config():
    import argparse

    from diffkfc.cli.train import add_arguments, config_from_args

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    assert config_from_args(parser.parse_args(["--data", "d", "--compile", "--step-graphs"])).step_graphs is True
    assert config_from_args(parser.parse_args(["--data", "d"])).step_graphs is False
    cfg = config_from_args(parser.parse_args(["--data", "d", "--compile", "--length-bucket", "32",
                                              "--compile-shapes", "static"]))
    assert (cfg.compile, cfg.compile_shapes, cfg.length_bucket) == ("inductor", "static", 32)
    assert config_from_args(parser.parse_args(["--data", "d"])).compile_shapes == "auto"
    with pytest.raises(ValueError, match="step_graphs"):
        config_from_args(parser.parse_args(["--data", "d", "--compile", "--compile-mode", "reduce-overhead",
                                            "--step-graphs"]))


def test_train_on_cpu_with_step_graphs_is_refused_before_any_work(tmp_path):
    from diffkfc.training import train

    with pytest.raises(ValueError, match="step_graphs: whole-step CUDA graphs need a CUDA device"):
        train(TrainConfig(out=str(tmp_path / "run"), preset="tiny", max_steps=2, device="cpu", step_graphs=True))
    assert not (tmp_path / "run").exists()


def _steps(graphs: bool, precision=None):
    sk = get_skeleton("deepmimic")
    cfg = model_config("tiny", feature_dim=sk.feature_size, text_encoder="hash")
    torch.manual_seed(0)
    net = DiffKFC(cfg).to("cuda")
    from diffkfc.training.losses import LossWeights

    step = TrainStep(
        model=net, net=net, optimizer=torch.optim.Adam(net.parameters(), lr=1e-3, fused=True),
        ema=EMA(net, decay=0.999), schedule=NoiseSchedule(num_steps=100).to("cuda"), device=torch.device("cuda"),
        amp_dtype=precision, grad_clip=1.0, step_graphs=graphs,
        loss_kwargs=dict(skeleton=sk, mean=torch.zeros(sk.feature_size, device="cuda"),
                         std=torch.ones(sk.feature_size, device="cuda"), weights=LossWeights()))
    g = torch.Generator().manual_seed(1)
    batches = []
    for n in (24, 32):  # two padded lengths: two graphs
        lengths = torch.randint(8, n + 1, (3,), generator=g)
        mask = torch.arange(n)[None] < lengths[:, None]
        feats = torch.randn(3, n, sk.feature_size, generator=g) * 0.1 * mask[..., None]
        batches.append((MotionBatch(feats, lengths, mask, ["a"] * 3, [""] * 3).to(torch.device("cuda")),
                        torch.randn(3, cfg.text_dim, generator=g).cuda()))
    return step, net, batches


@pytest.mark.skipif(not HAS_CUDA, reason="needs a GPU")
@pytest.mark.parametrize("precision", [None, torch.bfloat16], ids=["fp32", "bf16"])
def test_recorded_steps_match_eager_steps(precision):
    runs = {}
    for graphs in (False, True):
        step, net, batches = _steps(graphs, precision)
        losses = []
        for i in range(8):  # each shape: eager, recorded + replayed, then replayed 2 more times
            seed = step_seed(0, i, 0, 1)
            seed_globals(seed)  # dropout's generator, as the training loop seeds it
            b, emb = batches[i % 2]
            terms = step(b, emb, step_generator(seed, torch.device("cuda")))
            losses.append(torch.stack([terms["loss"], terms["grad_norm"]]).cpu())
        runs[graphs] = (torch.stack(losses), [p.detach().clone() for p in net.parameters()],
                        [s.clone() for s in step.ema.shadow.values()], step)
    (l0, p0, e0, _), (l1, p1, e1, graphed) = runs[False], runs[True]
    assert graphed._graphs.replays == 6 and len(graphed._graphs.graphs) == 2
    assert all(e.graph is not None for e in graphed._graphs.graphs.values())
    torch.testing.assert_close(l1, l0, rtol=1e-5, atol=1e-6)
    for a, b in zip(p1 + e1, p0 + e0):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
    assert not torch.equal(l0[2], l0[4]), "steps of one shape must differ (new draws every replay)"


@pytest.mark.skipif(not HAS_CUDA, reason="needs a GPU")
def test_a_step_that_cannot_be_recorded_runs_eagerly_with_a_warning():
    def update(x, w):
        s = (x * w).sum()
        if float(s) > -1e30:  # a host read: not capturable
            return {"s": s * 2}
        return {"s": s}

    graphs = StepGraphs()
    x, w = torch.ones(4, device="cuda"), torch.full((4,), 2.0, device="cuda")
    assert float(graphs.run(update, (x, w))["s"]) == 16.0  # the warm-up step, eager
    with pytest.warns(RuntimeWarning, match="could not be recorded"):
        assert float(graphs.run(update, (x, w * 2))["s"]) == 32.0
    assert float(graphs.run(update, (x, w * 3))["s"]) == 48.0  # eager from then on, no second warning
    assert graphs.replays == 0


@pytest.mark.skipif(not HAS_CUDA, reason="needs a GPU")
def test_replays_read_new_inputs_and_return_copies():
    graphs = StepGraphs()

    def update(x, w):
        return {"s": (x * w).sum(), "k": 3.0}

    x = torch.arange(4.0, device="cuda")
    outs = [graphs.run(update, (x + i, torch.ones(4, device="cuda"))) for i in range(4)]
    assert [float(o["s"]) for o in outs] == [6.0, 10.0, 14.0, 18.0]  # each its own step, kept after the next
    assert outs[-1]["k"] == 3.0 and graphs.replays == 3


@pytest.mark.skipif(not HAS_CUDA, reason="needs a GPU")
def test_shapes_past_the_cap_run_eagerly_with_one_warning():
    graphs = StepGraphs(max_graphs=1)

    def update(x):
        return {"s": x.sum()}

    for n in (3, 3):  # shape 3: eager, then recorded and replayed
        assert float(graphs.run(update, (torch.ones(n, device="cuda"),))["s"]) == 3.0
    graphs.run(update, (torch.ones(5, device="cuda"),))  # shape 5's warm-up step
    with pytest.warns(RuntimeWarning, match="1 batch shapes recorded already"):
        assert float(graphs.run(update, (torch.ones(5, device="cuda"),))["s"]) == 5.0
    assert float(graphs.run(update, (torch.full((5,), 2.0, device="cuda"),))["s"]) == 10.0
    assert len([e for e in graphs.graphs.values() if e.graph is not None]) == 1 and graphs.replays == 1


@pytest.mark.skipif(not HAS_CUDA, reason="needs a GPU")
def test_a_failed_capture_after_random_draws_leaves_the_generator_as_eager():
    """A capture that fails after dropout drew numbers (here a host read) must not leave the
    default CUDA generator in capture mode (the eager step would fail: "Offset increment outside
    graph capture"); the steps then draw exactly what eager steps from the same seed draw."""
    def update(x):
        s = torch.nn.functional.dropout(x, 0.5, training=True).sum()
        if float(s) > -1e30:  # a host read after the draw: not capturable
            return {"s": s}
        return {"s": -s}

    x = torch.ones(4096, device="cuda")
    torch.manual_seed(3)
    eager = [update(x)["s"] for _ in range(3)]
    torch.manual_seed(3)
    graphs = StepGraphs()
    got = [graphs.run(update, (x,))["s"]]  # the warm-up step
    with pytest.warns(RuntimeWarning, match="could not be recorded"):
        got.append(graphs.run(update, (x,))["s"])
    got.append(graphs.run(update, (x,))["s"])
    assert graphs.replays == 0 and len({float(s) for s in eager}) == 3
    torch.testing.assert_close(torch.stack(got), torch.stack(eager), rtol=0, atol=0)


@pytest.mark.skipif(not HAS_CUDA, reason="needs a GPU")
def test_capture_survives_pinned_memory_work_of_another_thread():
    """A data loader's pin-memory thread allocates and fills pinned buffers while the step is
    recorded (``--num-workers`` with ``--step-graphs``): the recording must not be invalidated."""
    import threading

    ready, done = threading.Event(), threading.Event()
    errors = []

    def pin():
        ready.wait(30)
        try:
            getattr(torch._C, "_host_emptyCache", lambda: None)()  # fresh cudaHostAlloc calls (new batch sizes)
            for k in range(4):
                torch.randn(3 << (18 + k)).pin_memory()
        except Exception as exc:  # noqa: BLE001 — reported by the test
            errors.append(exc)
        done.set()

    def update(x, w):
        y = torch.nn.functional.dropout(x * w, 0.1, training=True)
        if torch.cuda.is_current_stream_capturing():
            ready.set()
            done.wait(30)  # the other thread's CUDA host work happens during the capture
        return {"s": y.sum()}

    thread = threading.Thread(target=pin)
    thread.start()
    graphs = StepGraphs()
    x, w = torch.ones(256, device="cuda"), torch.full((256,), 2.0, device="cuda")
    graphs.run(update, (x, w))  # warm-up, eager
    graphs.run(update, (x, w))  # recorded while the thread pins
    thread.join(30)
    assert not errors and done.is_set()
    assert all(e.graph is not None for e in graphs.graphs.values()) and len(graphs.graphs) == 1
    assert torch.isfinite(graphs.run(update, (x, w))["s"]) and graphs.replays == 2
