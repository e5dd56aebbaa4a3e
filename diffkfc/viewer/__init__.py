"""A browser viewer for sampled motions: ``diffkfc view DIR`` writes ``DIR/index.html``.

One self-contained page (three.js vendored and inlined, motion data embedded) that works
offline from ``file://``: each motion's skeleton on a floor grid with its root trajectory,
the keyframe poses as orange ghosts, the text prompt, a timeline with keyframe ticks,
play/pause, frame stepping, speed, scrubbing and an orbit camera that can follow the
body; a grid mode playing several motions side by side in sync; a table of the manifest
that selects the motion. ``docs/viewer.md`` describes the page and its JavaScript API
(``window.diffkfc``).

Writing the page needs numpy and the skeleton registry (:mod:`diffkfc.data.skeleton`);
viewing it needs only a browser with WebGL.
"""
from .motions import NoMotionsError, collect_motions, decode_joints, encode_joints
from .page import PAGE, render_page, write_viewer
from .serve import make_server

__all__ = ["write_viewer", "render_page", "collect_motions", "encode_joints", "decode_joints", "NoMotionsError",
           "PAGE", "make_server"]
