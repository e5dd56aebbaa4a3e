"""The caption-embedding cache of a data set directory.

Training reads text embeddings from ``<data>/text_cache.safetensors``
(:class:`diffkfc.model.text.TextCache`), so a run needs no language-model package when
the cache exists — e.g. embed with MiniLM on a CPU machine, carry the directory to the
GPU machine. The cache is used when it holds the configured encoder's embeddings (same
name and size) for every caption of the split; otherwise rank 0 builds it with the
encoder (other ranks wait at a barrier). A cache of *another* encoder is never
overwritten: that encoder's embeddings then go to ``text_cache.<encoder>.safetensors``.
"""
from __future__ import annotations

import logging
from pathlib import Path
from typing import Sequence

from .ddp import DistContext

__all__ = ["CACHE_FILE", "ensure_text_cache", "cache_candidates"]

log = logging.getLogger("diffkfc.cli.train")

CACHE_FILE = "text_cache.safetensors"


def cache_candidates(root: str | Path, encoder: str) -> list[Path]:
    root = Path(root)
    return [root / CACHE_FILE, root / f"text_cache.{encoder}.safetensors"]


def _usable(path: Path, encoder: str, dim: int, captions: Sequence[str]):
    """The loaded cache if it fits; ``None`` if absent; ``False`` if of another encoder."""
    from ..model.text import TextCache

    if not path.is_file():
        return None
    try:
        cache = TextCache.load(path)
    except ValueError as exc:
        log.warning("ignoring unreadable text cache %s (%s)", path, exc)
        return False
    if cache.name != encoder or cache.dim != dim:
        return False
    return cache if all(c in cache for c in captions) else None


def _find(root: Path, encoder: str, dim: int, captions: Sequence[str]):
    target = None
    for path in cache_candidates(root, encoder):
        found = _usable(path, encoder, dim, captions)
        if found:
            return found, path
        if found is None and target is None:
            target = path  # absent, or this encoder's but missing captions: (re)build here
    return None, target


def ensure_text_cache(
    root: str | Path,
    encoder: str,
    captions: Sequence[str],
    *,
    ctx: DistContext | None = None,
    encoder_path: str | None = None,
    dim: int | None = None,
):
    """Load (building on rank 0 first if needed) the ``TextCache`` for ``captions``."""
    from ..model.config import TEXT_DIMS
    from ..model.text import TextCache, make_text_encoder

    root = Path(root)
    ctx = ctx or DistContext()
    dim = int(dim if dim is not None else TEXT_DIMS[encoder])
    captions = [c for c in dict.fromkeys(captions) if c]
    if ctx.is_main:
        cache, target = _find(root, encoder, dim, captions)
        if cache is None:
            if target is None:
                raise ValueError(f"{root}: no place for a {encoder} text cache (both {CACHE_FILE} and "
                                 f"text_cache.{encoder}.safetensors hold other encoders' embeddings)")
            kwargs = {}
            if encoder == "clip":
                if encoder_path is None:
                    raise ValueError("--text-encoder clip needs --text-encoder-path <local CLIP ViT-B/32 folder>")
                kwargs["path"] = encoder_path
            elif encoder == "hash":
                kwargs["dim"] = dim
            elif encoder_path is not None:
                kwargs["model_path"] = encoder_path
            if target.is_file():  # this encoder's cache lacking captions: extend it
                try:
                    old = TextCache.load(target)
                    if old.name == encoder and old.dim == dim:
                        captions = list(dict.fromkeys([*old.captions, *captions]))
                except ValueError:
                    pass
            log.info("building the %s text cache of %d captions at %s", encoder, len(captions), target)
            TextCache.build(captions, make_text_encoder(encoder, **kwargs), target)
    ctx.barrier()
    cache, _ = _find(root, encoder, dim, captions)
    if cache is None:
        raise ValueError(f"{root}: the {encoder} text cache is missing or incomplete after building it")
    return cache
