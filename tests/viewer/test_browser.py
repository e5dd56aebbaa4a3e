"""The viewer page in a real browser (headless Chromium, from ``file://``).

Skipped, with the reason, where Chromium or playwright is missing (see ``_browser.py``).
"""
from __future__ import annotations

import io

import numpy as np
import pytest

from diffkfc.io import load_motion_npz
from diffkfc.viewer import write_viewer

from ._browser import FLAGS, chromium_or_skip
from ._fixtures import sample_folder

IDS = ["walk", "walk_inpaint", "run"]
MM = 0.0005 + 1e-6  # joints are stored to the millimetre


@pytest.fixture(scope="module")
def browser():
    exe = chromium_or_skip()
    from playwright.sync_api import sync_playwright

    pw = sync_playwright().start()
    try:
        b = pw.chromium.launch(executable_path=exe, args=FLAGS, headless=True)
    except Exception as e:  # noqa: BLE001 — a Chromium that cannot start is a reason to skip, said
        pw.stop()
        pytest.skip(f"Chromium at {exe} did not start: {e}")
    yield b
    b.close()
    pw.stop()


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    out = sample_folder(tmp_path_factory.mktemp("viewer") / "run")
    write_viewer(out)
    return out


@pytest.fixture()
def page(browser, folder):
    """The page, paused at frame 0; ``page.errors`` collects console errors and uncaught exceptions."""
    pg = browser.new_page(viewport={"width": 1000, "height": 760})
    pg.errors = []
    pg.on("console", lambda m: m.type == "error" and pg.errors.append(f"console: {m.text}"))
    pg.on("pageerror", lambda e: pg.errors.append(f"pageerror: {e}"))
    pg.goto((folder / "index.html").as_uri() + "#paused")
    pg.wait_for_function("window.diffkfc !== undefined", timeout=20000)
    yield pg
    pg.close()


def _records(folder):
    return {i: load_motion_npz(folder / f"{i}.npz") for i in IDS}


def _pixels(pg, selector: str) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(pg.locator(selector).screenshot())).convert("RGB"), np.float64)


def _orange(px: np.ndarray) -> int:  # the keyframe colour, lit (d9480f)
    r, g, b = px[..., 0], px[..., 1], px[..., 2]
    return int(((r > 140) & (r - g > 50) & (g - b > 15)).sum())


def _blue(px: np.ndarray) -> int:  # the body colour, lit (1f5fa8)
    r, g, b = px[..., 0], px[..., 1], px[..., 2]
    return int(((b - r > 60) & (b > 110)).sum())


def test_draws_without_errors(page):
    assert page.evaluate("diffkfc.motions.map(m => m.id)") == IDS
    assert page.locator("canvas").count() == 1
    page.evaluate("diffkfc.setFrame(5)")  # not a keyframe: blue body, orange ghosts
    px = _pixels(page, ".view canvas")
    assert px.std(axis=(0, 1)).max() > 10, "the canvas is blank"
    assert _blue(px) > 100 and _orange(px) > 100, (_blue(px), _orange(px))
    page.evaluate("diffkfc.setFrame(13)")  # a keyframe: the body turns orange
    on_key = _pixels(page, ".view canvas")
    assert _blue(on_key) < _blue(px) / 10 and _orange(on_key) > _orange(px)
    assert page.evaluate("document.querySelector('.view').classList.contains('on-key')")
    page.locator("#ghosts").uncheck()
    assert _orange(_pixels(page, ".view canvas")) < _orange(on_key)
    assert page.errors == []


def test_pose_at_keyframes_equals_the_npz(page, folder):
    for job_id, rec in _records(folder).items():
        page.evaluate("id => diffkfc.select(id)", job_id)
        assert page.evaluate("diffkfc.current") == job_id
        for k in rec.keyframe_idx.tolist():
            assert page.evaluate("k => diffkfc.setFrame(k)", k) == k
            assert page.evaluate("diffkfc.frame") == k
            np.testing.assert_allclose(page.evaluate("k => diffkfc.pose(k)", k), rec.joints[k], rtol=0, atol=MM)
            (drawn,) = page.evaluate("diffkfc.drawn()")  # read back from the scene
            assert drawn["id"] == job_id
            np.testing.assert_allclose(drawn["joints"], rec.joints[k], rtol=0, atol=MM + 1e-4)
            assert "keyframe" in page.locator("#readout").inner_text()
    with pytest.raises(Exception, match="frame must be an integer"):
        page.evaluate("diffkfc.pose(30)")  # run has 30 frames
    assert page.errors == []


def test_ticks_match_keyframe_idx(page, folder):
    for job_id, rec in _records(folder).items():
        page.locator(f"#motions tr[data-id='{job_id}'] td:nth-child(2)").click()  # the table selects
        assert page.evaluate("diffkfc.current") == job_id
        ticks = page.locator("#ticks .tick")
        frames = [int(f) for f in ticks.evaluate_all("ts => ts.map(t => t.dataset.frame)")]
        assert frames == rec.keyframe_idx.tolist()
        lefts = ticks.evaluate_all("ts => ts.map(t => t.getBoundingClientRect().left)")
        assert lefts == sorted(lefts) and len(set(lefts)) == len(lefts)
        assert page.locator("#scrub").get_attribute("max") == str(rec.length - 1)
        ticks.nth(1).click()
        assert page.evaluate("diffkfc.frame") == rec.keyframe_idx[1]
    assert page.errors == []


def test_grid_mode_plays_every_motion_in_sync(page, folder):
    recs = _records(folder)
    page.locator("#mode-grid").click()
    assert page.evaluate("diffkfc.mode") == "grid"
    assert page.locator("canvas").count() == len(IDS)
    assert page.locator(".view").evaluate_all("vs => vs.map(v => v.dataset.motion)") == IDS
    page.evaluate("diffkfc.setFrame(35)")  # run (30 frames) holds its last pose
    for view in page.evaluate("diffkfc.drawn()"):
        rec = recs[view["id"]]
        np.testing.assert_allclose(view["joints"], rec.joints[min(35, rec.length - 1)], rtol=0, atol=MM + 1e-4)
    for canvas in page.locator(".view canvas").all():
        from PIL import Image

        px = np.asarray(Image.open(io.BytesIO(canvas.screenshot())).convert("RGB"), np.float64)
        assert px.std(axis=(0, 1)).max() > 10
    page.locator("#motions tr[data-id='walk_inpaint'] input[type=checkbox]").uncheck()
    assert page.locator("canvas").count() == 2
    page.locator("#mode-single").click()
    assert page.locator("canvas").count() == 1
    assert page.errors == []


def test_controls(page):
    page.locator("#next").click()
    page.locator("#next").click()
    assert page.evaluate("diffkfc.frame") == 2
    page.locator("#prev").click()
    assert page.evaluate("diffkfc.frame") == 1
    page.keyboard.press("ArrowRight")
    assert page.evaluate("diffkfc.frame") == 2
    page.locator("#last").click()
    assert page.evaluate("diffkfc.frame") == 39
    page.locator("#first").click()
    assert page.evaluate("diffkfc.frame") == 0
    page.locator("#scrub").fill("17")  # scrubbing
    assert page.evaluate("diffkfc.frame") == 17
    page.locator("#speed").select_option("2")
    assert page.evaluate("diffkfc.speed") == 2
    page.locator("#play").click()
    assert page.evaluate("diffkfc.playing")
    page.wait_for_function("diffkfc.frame >= 22 || diffkfc.frame < 17", timeout=10000)
    page.locator("#play").click()
    stopped = page.evaluate("diffkfc.frame")
    page.wait_for_timeout(300)
    assert page.evaluate("diffkfc.frame") == stopped and not page.evaluate("diffkfc.playing")
    # follow is on by default here (the run travels 12 m); the f key toggles it
    assert page.evaluate("diffkfc.follow") is True and page.locator("#follow").is_checked()
    page.keyboard.press("f")
    assert page.evaluate("diffkfc.follow") is False and not page.locator("#follow").is_checked()
    page.locator("#follow").check()
    assert page.evaluate("diffkfc.follow") is True
    page.evaluate("diffkfc.select('run'); diffkfc.setFrame(29)")
    px = _pixels(page, ".view canvas")
    assert _blue(px) > 100 or _orange(px) > 100, "the followed body is out of view"
    assert page.errors == []


def test_odd_motions_load(browser, tmp_path):
    """A skeleton the registry does not know (joints only) and a one-frame motion."""
    from diffkfc.io import save_motion_npz

    rng = np.random.default_rng(0)
    save_motion_npz(tmp_path / "rig.npz", features=None, joints=rng.normal(size=(12, 5, 3)) + [0, 1, 0], text="rig",
                    keyframe_idx=[11], settings={}, seed=0, model_id="m", skeleton="my_rig", fps=30.0, length=12)
    save_motion_npz(tmp_path / "still.npz", features=None, joints=rng.normal(size=(1, 22, 3)), text="still",
                    keyframe_idx=[0], settings={}, seed=0, model_id="m", skeleton="t2m", fps=20.0, length=1)
    pg = browser.new_page(viewport={"width": 800, "height": 600})
    errors = []
    pg.on("console", lambda m: m.type == "error" and errors.append(m.text))
    pg.on("pageerror", lambda e: errors.append(str(e)))
    pg.goto(write_viewer(tmp_path).as_uri())
    pg.wait_for_function("window.diffkfc !== undefined", timeout=20000)
    pg.evaluate("diffkfc.pause(); diffkfc.select('rig'); diffkfc.setFrame(11)")
    assert _orange(_pixels(pg, ".view canvas")) > 20  # the joints, on their keyframe
    pg.evaluate("diffkfc.select('still')")
    assert pg.evaluate("diffkfc.setFrame(5)") == 0  # clamped to the one frame
    np.testing.assert_allclose(pg.evaluate("diffkfc.pose(0)"), load_motion_npz(tmp_path / "still.npz").joints[0],
                               rtol=0, atol=MM)
    pg.evaluate("diffkfc.setMode('grid')")
    assert pg.locator("canvas").count() == 2
    pg.close()
    assert errors == []
