"""``0`` / ``1`` environment switches (``DIFFKFC_*``) for opt-in code paths."""
from __future__ import annotations

import os

__all__ = ["env_switch"]


def env_switch(name: str, default: bool = False) -> bool:
    """The value of the switch ``name``: ``1`` on, ``0`` off, unset or empty ``default``;
    anything else is an error naming it."""
    setting = os.environ.get(name) or ("1" if default else "0")
    if setting not in ("0", "1"):
        raise ValueError(f"{name} must be 0 or 1, got {setting!r}")
    return setting == "1"
