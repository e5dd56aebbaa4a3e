"""Stick-figure animation of a motion (gif or mp4), keyframes highlighted.

Drawing: a 3D stick figure on a ground grid (at the lowest joint height of the motion),
the root trajectory on the ground, every keyframe pose as a faint ghost (visible on all
frames) and the figure itself drawn in the keyframe colour on keyframe frames. Data are
y up; the plot's vertical axis is y. The camera is fixed over the whole motion, or, when
the motion travels far (``follow=None`` decides: trajectory span > 2 x the pose size),
follows the root with a window of one pose size; things outside the window are hidden.

matplotlib (extra ``viz``) is imported on first use, without pyplot and without touching
the global backend (an Agg canvas is attached to a bare ``Figure``). gif frames are drawn
on that canvas and saved by Pillow with one palette for the whole motion (:func:`_gif_palette`);
mp4 goes through ``FFMpegWriter`` with the ffmpeg of ``imageio-ffmpeg`` or the one on
``PATH``. Files are written atomically.
"""
from __future__ import annotations

import math
import shutil
from pathlib import Path

import numpy as np

from ._checks import check_fps, check_joints, check_keyframe_idx
from .atomic import atomic_write

__all__ = ["render_motion"]

BODY_COLOUR, KEY_COLOUR = "#1f5fa8", "#d9480f"


def _ffmpeg_exe() -> str:
    try:
        import imageio_ffmpeg

        return imageio_ffmpeg.get_ffmpeg_exe()
    except Exception:  # not installed, or its binary missing
        pass
    exe = shutil.which("ffmpeg")
    if exe is None:
        raise RuntimeError("writing .mp4 needs ffmpeg: `pip install imageio-ffmpeg` (or put ffmpeg on "
                           "PATH, e.g. `apt-get install ffmpeg`), or write a .gif instead")
    return exe


def _segments(points: np.ndarray, pairs: np.ndarray) -> np.ndarray:
    """``[..., J, 3]`` -> ``[..., 3 * len(pairs), 3]`` polyline of bones separated by NaN rows."""
    seg = points[..., pairs, :]  # [..., B, 2, 3]
    nan = np.full(seg.shape[:-2] + (1, 3), np.nan)
    return np.concatenate([seg, nan], axis=-2).reshape(points.shape[:-2] + (-1, 3))


def _grid(x0, x1, z0, z1, y, step) -> np.ndarray:
    xs = np.arange(math.floor(x0 / step), math.ceil(x1 / step) + 1) * step
    zs = np.arange(math.floor(z0 / step), math.ceil(z1 / step) + 1) * step
    lines = [[(x, y, z0), (x, y, z1), (np.nan,) * 3] for x in xs]
    lines += [[(x0, y, z), (x1, y, z), (np.nan,) * 3] for z in zs]
    return np.asarray(lines, np.float64).reshape(-1, 3)


def _clip(points: np.ndarray, cx, cz, r) -> np.ndarray:
    out = points.copy()
    outside = (np.abs(points[..., 0] - cx) > r) | (np.abs(points[..., 2] - cz) > r)
    out[outside] = np.nan
    return out


def _gif_palette(samples):
    """One 255-colour palette (median cut) for every frame of a gif, from a strip of
    ``samples`` (PIL RGB frames: a few spread over the motion and its keyframe frames, so
    the keyframe colour is in it). Quantising each frame to its own palette, as matplotlib's
    ``PillowWriter`` leaves PIL to do, took 40 % of a gif's time (8.6 ms of ~22 a frame)."""
    from PIL import Image

    w, h = samples[0].size
    strip = Image.new("RGB", (w * len(samples), h))
    for i, im in enumerate(samples):
        strip.paste(im, (i * w, 0))
    return strip.quantize(colors=255, method=Image.Quantize.MEDIANCUT)


def _save_gif(images, palette, path, fps: float) -> None:
    """``images`` (PIL RGB) mapped onto ``palette`` (nearest colour, no dithering) and saved as
    one looping gif of ``int(1000 / fps)`` ms frames (as ``PillowWriter``)."""
    from PIL import Image

    frames = [im.quantize(palette=palette, dither=Image.Dither.NONE) for im in images]
    frames[0].save(path, format="GIF", save_all=True, append_images=frames[1:], duration=int(1000 / fps), loop=0)


def render_motion(joints, skeleton, path, *, fps: float = 20.0, keyframe_idx=(), title: str = "",
                  size: tuple[float, float] = (4.0, 4.0), dpi: int = 80, stride: int = 1,
                  max_frames: int | None = None, follow: bool | None = None,
                  elev: float = 15.0, azim: float = -60.0, fsync: bool = True) -> Path:
    """Render ``joints [T, J, 3]`` (metres, y up) on ``skeleton`` to ``path`` (``.gif``/``.mp4``).

    Every ``stride``-th frame is drawn (raised so that at most ``max_frames`` are drawn);
    playback runs at ``fps / stride`` so the duration stays real. A drawn frame is a
    keyframe frame when a keyframe lies in its stride window. Written atomically (``fsync``:
    as :func:`~diffkfc.io.atomic_write`). Returns the path.
    """
    path = Path(path)
    fmt = path.suffix.lower()
    if fmt not in (".gif", ".mp4"):
        raise ValueError(f"path must end in .gif or .mp4, got {str(path)!r}")
    pos = check_joints(joints, skeleton)
    t = pos.shape[0]
    fps = check_fps(fps)
    keys = np.unique(check_keyframe_idx(keyframe_idx, t))
    if isinstance(stride, bool) or not isinstance(stride, (int, np.integer)) or stride < 1:
        raise ValueError(f"stride must be an int >= 1, got {stride!r}")
    if max_frames is not None:
        if isinstance(max_frames, bool) or not isinstance(max_frames, (int, np.integer)) or max_frames < 1:
            raise ValueError(f"max_frames must be an int >= 1 or None, got {max_frames!r}")
        stride = max(stride, math.ceil(t / max_frames))
    ffmpeg = _ffmpeg_exe() if fmt == ".mp4" else None
    from matplotlib import animation, rc_context
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from PIL import Image

    pairs = np.array([(p, j) for j, p in enumerate(skeleton.parents) if p >= 0], dtype=np.int64).reshape(-1, 2)
    floor = pos[..., 1].min()
    root = pos[:, 0]
    rel = pos - root[:, None]
    radius = 0.55 * max(np.abs(rel[..., [0, 2]]).max() * 2, pos[..., 1].max() - floor, 0.5)
    span = np.ptp(root[:, [0, 2]], axis=0).max()
    follow = bool(span > 4 * radius) if follow is None else bool(follow)
    lo, hi = pos.reshape(-1, 3).min(0), pos.reshape(-1, 3).max(0)
    centre = (lo + hi) / 2
    half = max(radius, 0.55 * (hi - lo)[[0, 2]].max())
    step = 0.5 if half < 3 else float(10 ** math.floor(math.log10(half)))

    bones = _segments(pos, pairs)  # [T, 3B, 3]
    ghosts = _segments(pos[keys], pairs).reshape(-1, 3) if keys.size else np.zeros((0, 3))
    trail = np.column_stack([root[:, 0], np.full(t, floor), root[:, 2]])
    swap = lambda p: (p[..., 0], -p[..., 2], p[..., 1])  # noqa: E731  (y up -> plot z up)

    width, height = (round(s * dpi / 2) * 2 / dpi for s in size)  # even pixels for h264
    fig = Figure(figsize=(width, height), dpi=dpi)
    FigureCanvasAgg(fig)
    ax = fig.add_axes((0, 0, 1, 0.92), projection="3d")
    ax.set_axis_off()
    ax.view_init(elev=elev, azim=azim)
    try:
        ax.set_box_aspect((1, 1, 1), zoom=1.35)  # matplotlib >= 3.6
    except TypeError:
        ax.set_box_aspect((1, 1, 1))
    grid_line, = ax.plot([], [], [], color="0.8", lw=0.6)
    trail_line, = ax.plot([], [], [], color="0.5", lw=1.0, ls="--")
    ghost_line, = ax.plot([], [], [], color=KEY_COLOUR, lw=1.2, alpha=0.3)
    body_line, = ax.plot([], [], [], color=BODY_COLOUR, lw=2.0, marker="o", ms=2.5)
    # the title (constant: drawn once into a fixed camera's background) and, on the line below
    # it, the frame counter (the only text drawn per frame: text is most of a frame's cost)
    fig.text(0.5, 0.97, title, ha="center", va="top", fontsize=8)
    line = 1.2 * 8 / 72 / height  # one line of 8-point text, in figure units
    label = fig.text(0.5, 0.97 - (title.count("\n") + 1) * line if title else 0.97, "", ha="center", va="top",
                     fontsize=8)

    def set_window(cx, cz, r):
        ax.set_xlim(cx - r, cx + r)
        ax.set_ylim(-cz - r, -cz + r)
        ax.set_zlim(floor, floor + 2 * r)

    if not follow:
        set_window(centre[0], centre[2], half)
        grid_line.set_data_3d(*swap(_grid(centre[0] - half, centre[0] + half, centre[2] - half,
                                          centre[2] + half, floor, step)))
        trail_line.set_data_3d(*swap(trail))
        ghost_line.set_data_3d(*swap(ghosts))
    frames = np.arange(0, t, stride)

    def is_key_frame(f: int) -> bool:  # a keyframe lies in the frame's stride window
        return bool(np.any((keys >= f) & (keys < f + stride)))

    def draw(f: int) -> None:
        is_key = is_key_frame(f)
        if follow:
            cx, cz = root[f, 0], root[f, 2]
            set_window(cx, cz, radius)
            grid_line.set_data_3d(*swap(_grid(cx - radius, cx + radius, cz - radius, cz + radius, floor, step)))
            trail_line.set_data_3d(*swap(_clip(trail, cx, cz, radius)))
            ghost_line.set_data_3d(*swap(_clip(ghosts, cx, cz, radius)))
        body_line.set_data_3d(*swap(bones[f]))
        body_line.set_color(KEY_COLOUR if is_key else BODY_COLOUR)
        label.set_text(f"frame {f + 1}/{t}" + ("  [keyframe]" if is_key else ""))

    def write(tmp: Path) -> None:
        if fmt == ".gif":
            images = []
            canvas = fig.canvas
            if not follow:  # a fixed camera: the grid, trail and ghosts drawn once, each frame blits the rest
                body_line.set_visible(False)
                label.set_visible(False)
                canvas.draw()
                background = canvas.copy_from_bbox(fig.bbox)
                body_line.set_visible(True)
                label.set_visible(True)
            for f in frames:
                draw(int(f))
                if follow:
                    canvas.draw()
                else:
                    canvas.restore_region(background)
                    ax.draw_artist(body_line)
                    fig.draw_artist(label)
                images.append(Image.fromarray(np.ascontiguousarray(np.asarray(canvas.buffer_rgba())[..., :3])))
            sample = [int(i) for i in np.linspace(0, len(frames) - 1, min(8, len(frames)))]
            sample += [i for i, f in enumerate(frames) if is_key_frame(int(f))][:8]
            _save_gif(images, _gif_palette([images[i] for i in dict.fromkeys(sample)]), tmp, fps / stride)
            return
        writer = animation.FFMpegWriter(fps=fps / stride, codec="h264")
        with rc_context({"animation.ffmpeg_path": ffmpeg} if ffmpeg else {}):
            with writer.saving(fig, str(tmp), dpi):
                for f in frames:
                    draw(int(f))
                    writer.grab_frame()

    atomic_write(path, write, fsync=fsync)
    return path
