"""Small motion folders for the viewer tests: our ``.npz`` files (and a manifest) on the
registry skeletons, written directly (no model)."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from diffkfc.io import save_motion_npz
from tests.io._motions import fk_motion, registry_skeleton


def write_motion(out: Path, job_id: str, *, skeleton: str = "t2m", frames: int = 40, seed: int = 0,
                 keyframes=(0, 13, 39), text: str | None = None, mode: str = "diffkfc", travel: float = 0.0) -> Path:
    """``out/<job_id>.npz``: an FK motion standing on the floor (lowest joint at y = 0)."""
    sk = registry_skeleton(skeleton)
    joints = fk_motion(sk, frames=frames, seed=seed)
    joints[..., 1] -= joints[..., 1].min()
    joints[..., 0] += np.linspace(0, travel, frames)[:, None]
    return save_motion_npz(out / f"{job_id}.npz", features=None, joints=joints,
                           text=text if text is not None else f"a person does motion {job_id}",
                           keyframe_idx=list(keyframes), settings={"mode": mode, "sampler": "ddim", "steps": 5},
                           seed=seed, model_id="test", skeleton=sk.name, fps=sk.fps, length=frames)


def write_manifest(out: Path, records: list[dict]) -> Path:
    lines = [json.dumps({"line": i + 1, "rank": 0, "time": 1.0 + i, "files": [], "message": "", **r})
             for i, r in enumerate(records)]
    (out / "manifest.jsonl").write_text("\n".join(lines) + "\n")
    return out / "manifest.jsonl"


def sample_folder(out: Path) -> Path:
    """Three motions (two skeletons, one travelling far) and a manifest with one failed job."""
    out.mkdir(parents=True, exist_ok=True)
    write_motion(out, "walk", frames=40, seed=1, keyframes=(0, 13, 26, 39), text="a person walks forward")
    write_motion(out, "walk_inpaint", frames=40, seed=1, keyframes=(0, 13, 26, 39), text="a person walks forward",
                 mode="inpaint")
    write_motion(out, "run", skeleton="deepmimic", frames=30, seed=2, keyframes=(5, 20), text="a person runs",
                 travel=12.0)
    write_manifest(out, [{"id": "walk", "status": "ok"}, {"id": "walk_inpaint", "status": "ok"},
                         {"id": "run", "status": "skipped", "message": "outputs exist"},
                         {"id": "broken", "status": "error", "message": "line 4: length must be >= 1"}])
    return out
