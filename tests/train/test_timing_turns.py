"""benchmarks/timing_turns.py: runs that share a GPU warm up together and time one at a time."""
import json
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]

PARTY = textwrap.dedent("""
    import json, sys, time
    sys.path.insert(0, {bench!r})
    from timing_turns import TimingTurns
    folder, parties, warm, fail = sys.argv[1], int(sys.argv[2]), float(sys.argv[3]), sys.argv[4] == "1"
    turns = TimingTurns(folder, parties, timeout_s=30, poll_s=0.02).start()
    try:
        time.sleep(warm)  # the compile and warm-up
        if fail:
            raise SystemExit(3)  # a party that fails before its turn
        ready = time.time()
        turns.take()
        turns.take()  # a second path keeps the turn
        t0 = time.time()
        time.sleep(0.3)  # the timed steps
        print(json.dumps({{"ready": ready, "t0": t0, "t1": time.time(), **turns.report}}))
    finally:
        turns.finish()
""").format(bench=str(ROOT / "benchmarks"))


def _parties(tmp_path, warms, fails=None):
    fails = fails or [False] * len(warms)
    procs = [subprocess.Popen([sys.executable, "-c", PARTY, str(tmp_path / "turns"), str(len(warms)), str(w),
                               "1" if f else "0"], stdout=subprocess.PIPE, text=True)
             for w, f in zip(warms, fails)]
    outs = [p.communicate(timeout=60)[0] for p in procs]
    return [p.returncode for p in procs], [json.loads(o) if o.strip() else None for o in outs]


def test_parties_time_one_at_a_time_after_all_warmed_up(tmp_path):
    codes, got = _parties(tmp_path, [0.0, 0.4, 0.8])
    assert codes == [0, 0, 0]
    last_ready = max(g["ready"] for g in got)
    assert all(g["t0"] >= last_ready for g in got)  # no one timed while another still warmed up
    spans = sorted((g["t0"], g["t1"]) for g in got)
    assert all(a[1] <= b[0] for a, b in zip(spans, spans[1:]))  # the timed windows never overlap
    assert sorted(g["turn"] for g in got) == [1, 2, 3]
    assert all(g["parties"] == 3 and not g["barrier_timed_out"] for g in got)
    assert got[0]["barrier_s"] >= 0.6  # the first-ready party waited for the slowest


def test_a_failed_party_is_not_waited_for(tmp_path):
    t0 = time.time()
    codes, got = _parties(tmp_path, [0.0, 0.2], fails=[False, True])
    assert codes[0] == 0 and codes[1] == 3 and got[1] is None
    assert not got[0]["barrier_timed_out"] and time.time() - t0 < 20


def test_a_party_not_started_yet_is_waited_for(tmp_path):
    from importlib import util

    spec = util.spec_from_file_location("timing_turns", ROOT / "benchmarks" / "timing_turns.py")
    mod = util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    turns = mod.TimingTurns(tmp_path / "t", 2, timeout_s=0.3, poll_s=0.05).start()
    assert turns.waiting_for() == 2  # the other has not started; this one is not ready
    turns.take()  # times out waiting for the second party and says so
    assert turns.report["barrier_timed_out"] and turns.report["turn"] == 1
    turns.finish()
    assert (tmp_path / "t" / f"{turns.name}.done").exists()
    with pytest.raises(ValueError, match="parties"):
        mod.TimingTurns(tmp_path, 0)


def test_bench_train_takes_its_turn(tmp_path, repo_script):
    """bench_train.py --take-turns: the result says its turn, and the matmul rate is still measured."""
    bench = repo_script("benchmarks/bench_train.py")
    out = tmp_path / "b.json"
    assert bench.main(["--preset", "tiny", "--batch-size", "2", "--steps", "2", "--warmup", "1", "--device", "cpu",
                       "--max-frames", "48", "--paths", "fast", "--take-turns", str(tmp_path / "turns"),
                       "--parties", "1", "--json", str(out)]) == 0
    got = json.loads(out.read_text())
    row = got["results"][0]
    assert row["timing_turns"]["turn"] == 1 and row["timing_turns"]["parties"] == 1
    assert got["matmul"]["tflops"] > 0 and row["fraction_of_matmul"] > 0
    assert len(list((tmp_path / "turns").glob("*.done"))) == 1
    for bad in (["--take-turns", str(tmp_path)], ["--parties", "2"]):
        with pytest.raises(SystemExit):
            bench.main(["--preset", "tiny", "--device", "cpu", *bad])
