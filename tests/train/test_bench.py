"""benchmarks/bench_train.py runs and writes its JSON (a tiny CPU smoke run)."""
import json


def test_bench_train_smoke(tmp_path, capsys, repo_script):
    bench = repo_script("benchmarks/bench_train.py")
    out = tmp_path / "b.json"
    assert bench.main(["--preset", "tiny", "--batch-size", "2", "--steps", "2", "--warmup", "1", "--device", "cpu",
                       "--max-frames", "48", "--json", str(out)]) == 0
    row = json.loads(out.read_text())["results"][0]
    assert row["preset"] == "tiny" and row["steps_per_s"] > 0 and row["samples_per_s"] == 2 * row["steps_per_s"]
    assert "CPU" in capsys.readouterr().out
