"""Fixtures for the data tests: the official HumanML3D sample and a converted DeepMimic dir."""
import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
# The official sample lives in ../shared beside the checkout; DIFFKFC_HUMANML3D_SAMPLE overrides.
SAMPLE_DIR = Path(os.environ.get("DIFFKFC_HUMANML3D_SAMPLE", REPO.parent / "shared" / "data" / "humanml3d_sample"))


@pytest.fixture(scope="session")
def sample_dir() -> Path:
    if not (SAMPLE_DIR / "new_joint_vecs_012314.npy").is_file():
        pytest.skip(f"official HumanML3D sample not found at {SAMPLE_DIR}")
    return SAMPLE_DIR
