"""Stick-figure gif/mp4 rendering and export_motion."""
from __future__ import annotations

import sys
import time

import numpy as np
import pytest

from diffkfc.io import export_motion, read_bvh, render_motion, save_motion_npz
from tests.io._motions import CHAIN, T2M_LIKE, fk_motion, registry_skeleton

pytest.importorskip("matplotlib")
Image = pytest.importorskip("PIL.Image")


def _frames(path) -> int:
    with Image.open(path) as im:
        return im.n_frames


def test_gif_frame_count_and_speed(tmp_path):
    pos = fk_motion(T2M_LIKE, frames=40, seed=1)
    start = time.perf_counter()
    path = render_motion(pos, T2M_LIKE, tmp_path / "m.gif", keyframe_idx=[0, 10, 39], title="a person")
    elapsed = time.perf_counter() - start
    assert path.stat().st_size > 1000 and _frames(path) == 40
    assert elapsed < 10, f"40 frames took {elapsed:.1f} s"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.gif"]


def test_stride_max_frames_and_follow(tmp_path):
    pos = fk_motion(CHAIN, frames=50, seed=2)
    pos[..., 0] += np.linspace(0, 20, 50)[:, None]  # travels far: the camera follows
    assert _frames(render_motion(pos, CHAIN, tmp_path / "a.gif", stride=5)) == 10
    assert _frames(render_motion(pos, CHAIN, tmp_path / "b.gif", max_frames=7, keyframe_idx=[3])) == 7
    assert _frames(render_motion(pos[:1], CHAIN, tmp_path / "c.gif", follow=False)) == 1


def test_keyframe_frames_use_the_keyframe_colour(tmp_path):
    pos = fk_motion(CHAIN, frames=6, seed=3)
    path = render_motion(pos, CHAIN, tmp_path / "k.gif", keyframe_idx=[2])

    def counts(frame):
        with Image.open(path) as im:
            im.seek(frame)
            r, g, b = np.moveaxis(np.asarray(im.convert("RGB")).astype(int), -1, 0)
        return {"orange": int(((r > 180) & (g < 120) & (b < 80)).sum()),  # full keyframe colour
                "warm": int((r > b + 40).sum()),  # includes the faint ghost
                "blue": int(((b > 120) & (r < 80)).sum())}

    plain, key = counts(1), counts(2)
    assert plain["warm"] > 0 and plain["orange"] == 0 and plain["blue"] > 0  # ghost visible
    assert key["orange"] > 0 and key["blue"] == 0


def test_bad_inputs(tmp_path):
    pos = fk_motion(CHAIN, frames=5)
    with pytest.raises(ValueError, match="joints"):
        render_motion(pos[:, :, :2], CHAIN, tmp_path / "a.gif")
    with pytest.raises(ValueError, match="joints.*4"):
        render_motion(pos[:, :3], CHAIN, tmp_path / "a.gif")
    bad = pos.copy()
    bad[0, 0, 0] = np.nan
    with pytest.raises(ValueError, match="joints.*NaN"):
        render_motion(bad, CHAIN, tmp_path / "a.gif")
    with pytest.raises(ValueError, match="keyframe_idx"):
        render_motion(pos, CHAIN, tmp_path / "a.gif", keyframe_idx=[5])
    with pytest.raises(ValueError, match="path"):
        render_motion(pos, CHAIN, tmp_path / "a.png")
    with pytest.raises(ValueError, match="stride"):
        render_motion(pos, CHAIN, tmp_path / "a.gif", stride=0)
    assert list(tmp_path.iterdir()) == []


def test_mp4_without_ffmpeg_says_how_to_get_it(tmp_path, monkeypatch):
    import diffkfc.io.render as render

    monkeypatch.setitem(sys.modules, "imageio_ffmpeg", None)
    monkeypatch.setattr(render.shutil, "which", lambda name: None)
    with pytest.raises(RuntimeError, match="imageio-ffmpeg"):
        render_motion(fk_motion(CHAIN, 5), CHAIN, tmp_path / "a.mp4")
    assert list(tmp_path.iterdir()) == []


def test_mp4_when_ffmpeg_available(tmp_path):
    import diffkfc.io.render as render

    try:
        render._ffmpeg_exe()
    except RuntimeError:
        pytest.skip("no ffmpeg (pip install imageio-ffmpeg)")
    path = render_motion(fk_motion(CHAIN, 12), CHAIN, tmp_path / "a.mp4", keyframe_idx=[4])
    assert path.stat().st_size > 1000


def _save(tmp_path, skeleton_name, pos):
    return save_motion_npz(tmp_path / "sample.npz", features=None, joints=pos, text="walks", keyframe_idx=[0, 9],
                           settings={}, seed=0, model_id="m", skeleton=skeleton_name, fps=20, length=len(pos) - 2)


def test_export_motion_with_given_skeleton(tmp_path):
    pos = fk_motion(T2M_LIKE, frames=12)
    npz = _save(tmp_path, "t2m_like", pos)
    out = export_motion(npz, tmp_path / "out", skeleton=T2M_LIKE)
    assert sorted(out) == ["bvh", "gif"] and out["bvh"].name == "sample.bvh"
    motion = read_bvh(out["bvh"])
    assert motion.positions.shape == (10, 22, 3) and _frames(out["gif"]) == 10
    only = export_motion(npz, {"gif": tmp_path / "x" / "y.gif"}, skeleton=T2M_LIKE, stride=2)
    assert list(only) == ["gif"] and _frames(only["gif"]) == 5
    with pytest.raises(ValueError, match="formats"):
        export_motion(npz, tmp_path, formats=("obj",), skeleton=T2M_LIKE)


def test_export_motion_looks_up_the_skeleton(tmp_path):
    skeleton = registry_skeleton("t2m")
    npz = _save(tmp_path, "t2m", fk_motion(skeleton, frames=12))
    out = export_motion(npz, formats=("bvh",))
    assert out["bvh"] == tmp_path / "sample.bvh" and out["bvh"].stat().st_size > 0
