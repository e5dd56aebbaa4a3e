"""``diffkfc convert``: prepare a dataset directory.

``diffkfc convert deepmimic [--out DIR]`` converts the motion-capture clips that ship in
``pybullet`` into a HumanML3D-format directory (:func:`diffkfc.data.convert_deepmimic`) and,
unless ``--embed none``, caches the caption embeddings of every split there
(``text_cache.safetensors``) so that training and sampling on a machine without a text
encoder package need nothing else. ``diffkfc convert embed --data DIR`` only builds that
cache (for an existing HumanML3D / KIT-ML directory).
"""
from __future__ import annotations

import argparse
from pathlib import Path

SPLITS = ("train", "val", "test")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("source", choices=["deepmimic", "embed"],
                        help="deepmimic: convert pybullet's clips; embed: cache caption embeddings of --data")
    parser.add_argument("--out", type=Path, default=None,
                        help="output directory for deepmimic (default: ~/.cache/diffkfc/deepmimic)")
    parser.add_argument("--data", type=Path, default=None, help="dataset directory for `embed`")
    parser.add_argument("--fps", type=float, default=20.0, help="frame rate of the converted data (default 20)")
    parser.add_argument("--tile-seconds", type=float, default=8.0, help="length looping clips are tiled to")
    parser.add_argument("--no-mirror", action="store_true", help="do not add left/right mirrored copies")
    parser.add_argument("--embed", default="minilm", choices=["minilm", "clip", "hash", "none"],
                        help="text encoder whose caption embeddings are cached (default minilm; none: skip)")
    parser.add_argument("--clip-path", default=None, help="local CLIP ViT-B/32 folder for --embed clip")


def embed_captions(root: Path, encoder: str, *, encoder_path: str | None = None) -> Path | None:
    """Cache the embeddings of every caption of ``root``'s splits; returns the cache file."""
    from diffkfc.data import MotionDataset
    from diffkfc.training.text import ensure_text_cache

    captions: list[str] = []
    for split in SPLITS:
        if (root / f"{split}.txt").is_file():
            captions += MotionDataset(root, split, random_crop=False).all_captions()
    if not captions:
        raise ValueError(f"{root}: no captions found in any of {', '.join(s + '.txt' for s in SPLITS)}")
    cache = ensure_text_cache(root, encoder, captions, encoder_path=encoder_path)
    return cache.path


def run_from_args(args) -> int:
    from diffkfc.data import convert_deepmimic, default_data_dir

    if args.source == "deepmimic":
        out = args.out or default_data_dir()
        root = convert_deepmimic(out, fps=args.fps, tile_seconds=args.tile_seconds, mirror=not args.no_mirror)
        print(f"wrote {root}")
    else:
        if args.data is None:
            raise ValueError("--data DIR is required for `diffkfc convert embed`")
        root = args.data
        if args.embed == "none":
            raise ValueError("--embed must name an encoder for `diffkfc convert embed`")
    if args.embed != "none":
        path = embed_captions(Path(root), args.embed, encoder_path=args.clip_path)
        print(f"caption embeddings ({args.embed}): {path}")
    return 0
