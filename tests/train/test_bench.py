"""benchmarks/bench_train.py runs and writes its JSON (a tiny CPU smoke run)."""
import importlib.util
import json

from .conftest import REPO


def test_bench_train_smoke(tmp_path, capsys):
    spec = importlib.util.spec_from_file_location("bench_train", REPO / "benchmarks" / "bench_train.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    out = tmp_path / "b.json"
    assert bench.main(["--preset", "tiny", "--batch-size", "2", "--steps", "2", "--warmup", "1", "--device", "cpu",
                       "--max-frames", "48", "--json", str(out)]) == 0
    row = json.loads(out.read_text())["results"][0]
    assert row["preset"] == "tiny" and row["steps_per_s"] > 0 and row["samples_per_s"] == 2 * row["steps_per_s"]
    assert "CPU" in capsys.readouterr().out
