"""benchmarks/bench_train.py runs and writes its JSON (a tiny CPU smoke run)."""
import json

import pytest
import torch


def test_bench_train_smoke(tmp_path, capsys, repo_script):
    bench = repo_script("benchmarks/bench_train.py")
    out = tmp_path / "b.json"
    assert bench.main(["--preset", "tiny", "--batch-size", "2", "--steps", "2", "--warmup", "1", "--device", "cpu",
                       "--max-frames", "48", "--json", str(out)]) == 0
    row = json.loads(out.read_text())["results"][0]
    assert row["preset"] == "tiny" and row["steps_per_s"] > 0 and row["samples_per_s"] == 2 * row["steps_per_s"]
    assert isinstance(row["knobs"], dict) and all(k.startswith(("DIFFKFC_", "TORCHINDUCTOR_")) for k in row["knobs"])
    # each timed step's own time: as many as timed, within the window's wall time
    assert len(row["step_ms"]) == 2 and all(t > 0 for t in row["step_ms"])
    assert sum(row["step_ms"]) <= 2 * row["ms_per_step"] * 1.001 and row["step_ms_max"] == max(row["step_ms"])
    assert row["gc_pauses"]["collections"] >= 0 and row["gc_pauses"]["ms"] >= 0
    out = capsys.readouterr().out
    assert "CPU" in out and "timed steps" in out and "median" in out


def test_gc_watch_counts_collections(repo_script):
    """GcWatch sees a collection run inside it, with its generation, and none after it ends."""
    import gc

    bench = repo_script("benchmarks/bench_train.py")
    with bench.GcWatch() as w:
        gc.collect(2)
    seen = w.summary()
    assert seen["collections"] >= 1 and seen["oldest_generation"] == 2 and seen["ms"] >= seen["longest_ms"] >= 0
    gc.collect()
    assert w.summary() == seen and w._callback not in gc.callbacks


def test_step_clock_durations(repo_script):
    """The clock's durations are the gaps between consecutive marks (host marks on the CPU)."""
    bench = repo_script("benchmarks/bench_train.py")
    assert bench.StepClock.durations_ms([1.0, 1.002, 1.005]) == pytest.approx([2.0, 3.0])
    assert bench.StepClock.durations_ms([]) == []
    marks = [bench.StepClock.mark(torch.device("cpu")) for _ in range(3)]
    assert all(isinstance(m, float) for m in marks) and all(d >= 0 for d in bench.StepClock.durations_ms(marks))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a GPU")
def test_step_clock_on_the_gpu(repo_script):
    """On CUDA the marks are events on the compute stream: a step of known GPU work reads longer
    than an empty one."""
    bench = repo_script("benchmarks/bench_train.py")
    device = torch.device("cuda")
    x = torch.randn(4096, 4096, device=device)
    marks = [bench.StepClock.mark(device)]
    marks.append(bench.StepClock.mark(device))
    for _ in range(8):
        x = x @ x / 64
    marks.append(bench.StepClock.mark(device))
    torch.cuda.synchronize(device)
    empty, busy = bench.StepClock.durations_ms(marks)
    assert busy > empty >= 0


def test_profile_kernel_classes(capsys, repo_script):
    """--profile's summary puts each kernel in its class and leaves host-side rows out."""
    import types

    bench = repo_script("benchmarks/bench_train.py")
    rows = [("nvjet_sm90_tst_128x160_64x5_2x1_v_bz_NNT", 400.0),
            ("cudnn_generated_fort_native_sdpa_sm90_flash_fprop", 200.0),
            ("triton_per_fused__to_copy_add_native_dropout_backward_native_layer_norm", 100.0),
            ("triton_red_fused_sum_19", 50.0), ("triton_poi_fused_add_3", 25.0),
            ("void at::native::multi_tensor_apply_kernel<...>", 25.0), ("Memcpy HtoD (Pinned -> Device)", 10.0),
            ("aten::mm", 999.0), ("cudaGraphLaunch", 999.0), ("some_other_kernel", 6.0)]
    events = [types.SimpleNamespace(key=k, self_device_time_total=us) for k, us in rows]
    bench.print_kernel_classes(events, 2)
    out = capsys.readouterr().out
    assert "(0.41 ms in all)" in out  # 816 µs over 2 steps; the aten:: and cuda* rows are not kernels
    lines = {ln.strip().split("  ")[0]: ln for ln in out.splitlines()[1:]}
    assert "0.200 ms" in lines["GEMM (cuBLAS)"] and "0.100 ms" in lines["attention (cuDNN / SDPA)"]
    assert "0.050 ms" in lines["Inductor: dropout / LayerNorm / GELU"]
    assert "0.025 ms" in lines["Inductor: other reductions"] and "0.003 ms" in lines["other"]


def test_bench_layer_checks_its_variants(capsys, repo_script):
    import pytest

    bench = repo_script("benchmarks/bench_layer.py")
    for bad in ("sdpa:2", "sdpa", "sdpa:0:0:philox", "sdpa:0:0:hash:1"):
        with pytest.raises(SystemExit):
            bench.main(["--variants", bad])
        assert "--variants" in capsys.readouterr().err


def test_profile_gpu_timeline(capsys, repo_script):
    """--profile's timeline merges overlapping device events (two streams) and sorts the idle
    gaps between them by size; host events are left out."""
    import types

    from torch.autograd import DeviceType

    bench = repo_script("benchmarks/bench_train.py")

    def ev(name, start, end, kind=DeviceType.CUDA):
        span = types.SimpleNamespace(start=start, end=end)
        return types.SimpleNamespace(name=name, device_type=kind, time_range=span)

    events = [ev("a", 0, 10), ev("copy", 5, 12), ev("b", 13, 20),  # overlap, then a 1 µs gap
              ev("c", 25, 30), ev("d", 230, 240),  # 5 µs, then 200 µs
              ev("aten::mm", 0, 1000, DeviceType.CPU)]
    events.append(ev("ProfilerStep#1", 0, 240))
    events[-1].is_user_annotation = True  # an annotation on the GPU row, not work
    bench.print_gpu_timeline(events, 2, 600.0)
    out = capsys.readouterr().out
    assert "2.5 device events" in out  # 5 events over 2 steps
    first = out.splitlines()[0]
    # busy: [0, 12] + [13, 20] + [25, 30] + [230, 240] = 34 µs; idle 1 + 5 + 200 = 206 µs; over 2 steps
    assert "busy 0.017 ms" in first and "idle between them 0.103 ms" in first
    assert "wall with the profiler 0.300 ms" in first
    lines = out.splitlines()
    assert "0.5 a step" in lines[1] and "0.5 a step" in lines[2] and "0.0 a step" in lines[3]
    assert "0.5 a step" in lines[4] and "0.100 ms a step" in lines[4]
    assert "gap     200.0 µs after 'c' before 'd'" in lines[5]
    assert "after 'copy' before 'b'" in out  # the event that ended the merged span


def test_bench_train_warm_cache_checks_its_argument(repo_script):
    bench = repo_script("benchmarks/bench_train.py")
    for bad in (["--warm-cache", "2/2", "--compile"], ["--warm-cache", "x", "--compile"], ["--warm-cache", "0/2"],
                ["--warm-cache", "0/2", "--compile", "--paths", "fast,reference"],
                ["--warm-cache", "0/2", "--compile", "--paths", "fast", "--take-turns", "t", "--parties", "2"]):
        with pytest.raises(SystemExit):
            bench.main(["--preset", "tiny", "--device", "cpu", *bad])


@pytest.mark.slow
def test_bench_train_warm_cache_runs_fill_the_timed_runs_compiles(tmp_path):
    """Two ``--warm-cache I/2`` runs side by side compile the static graphs of their lengths
    into Inductor's on-disk cache and time nothing; the timed ``--shapes static`` run after them
    reads every graph back (hits, no miss)."""
    import os
    import subprocess
    import sys

    from .conftest import REPO, run_process_group

    args = ["benchmarks/bench_train.py", "--preset", "tiny", "--batch-size", "4", "--steps", "4", "--warmup", "1",
            "--device", "cpu", "--paths", "fast", "--compile", "--shapes", "static", "--length-bucket", "8",
            "--min-frames", "30", "--max-frames", "48", "--group-by-length", "4"]
    cmd = [sys.executable]
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""),
               TORCHINDUCTOR_CACHE_DIR=str(tmp_path / "cache"), OMP_NUM_THREADS="1")
    warm = [subprocess.Popen([*cmd, *args, "--warm-cache", f"{i}/2", "--json", str(tmp_path / f"w{i}.json")], env=env,
                             cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True) for i in range(2)]
    for p in warm:
        out, _ = p.communicate(timeout=600)
        assert p.returncode == 0, out[-3000:]
    shares = [json.loads((tmp_path / f"w{i}.json").read_text())["results"][0] for i in range(2)]
    lengths = shares[0]["all_padded_lengths"]
    assert sorted(shares[0]["padded_lengths"] + shares[1]["padded_lengths"]) == sorted(lengths)
    assert all(s["compile_counters"].get("fxgraph_cache_miss", 0) >= 1 for s in shares if s["padded_lengths"])
    done = run_process_group([*cmd, *args, "--json", str(tmp_path / "t.json")], env=env, cwd=REPO, timeout=600)
    assert done.returncode == 0, done.stdout[-3000:]
    row = json.loads((tmp_path / "t.json").read_text())["results"][0]
    assert row["compile_counters"].get("fxgraph_cache_miss", 0) == 0, row["compile_counters"]
    assert row["compile_counters"].get("fxgraph_cache_hit", 0) >= len(lengths), row["compile_counters"]
