"""benchmarks/profile_world.py runs (a small CPU smoke run) and counts what it claims."""
import re


def test_profile_world_smoke(capsys, monkeypatch, repo_script):
    from diffkfc.sampling import world_linear

    # the script overrides the default choice of normal matrix: keep it to this test
    monkeypatch.setattr(world_linear, "dense_normal_matrix", world_linear.dense_normal_matrix)
    calls = {}
    for dense in ("off", "on"):
        mod = repo_script("benchmarks/profile_world.py")
        assert mod.main(["--device", "cpu", "--length", "40", "--keyframes", "4", "--iters", "3", "--reps", "1",
                         "--rows", "3", "--dense", dense]) == 0
        out = capsys.readouterr().out
        assert f"normal matrix {'itself' if dense == 'on' else 'factored'}" in out and "eager:" in out
        calls[dense] = int(re.search(r"ATen calls per correction \(non-view\): (\d+)", out).group(1))
    # the matrix itself: one batched matvec per CG iteration instead of the factored ~24 operations
    assert calls["on"] < calls["off"]
