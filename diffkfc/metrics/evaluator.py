"""Text–motion evaluators for FID, R-Precision, Diversity and MultiModality (T2M protocol).

An evaluator embeds texts and motions in a shared space (the official T2M evaluator of
Guo et al. 2022 for HumanML3D / KIT).  Anything with the two methods of
:class:`Evaluator` works with :func:`evaluator_metrics` and ``diffkfc eval``.

No evaluator ships with diffkfc yet: the official T2M weights are not on disk here, and
:func:`load_evaluator` says so instead of guessing a format.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Protocol, Sequence, runtime_checkable

import numpy as np

from . import motion as M

__all__ = ["Evaluator", "load_evaluator", "evaluator_metrics", "NO_EVALUATOR_NOTE"]

NO_EVALUATOR_NOTE = (
    "FID / R-Precision / Diversity: n/a, since they need a text–motion evaluator (--evaluator DIR). "
    "The official T2M evaluator weights are not available here, so these columns are not computed."
)


@runtime_checkable
class Evaluator(Protocol):
    """``encode_text(texts) -> [B, E]``; ``encode_motion(features [B, N, F] un-normalised,
    lengths [B]) -> [B, E]`` (numpy or torch)."""

    def encode_text(self, texts: Sequence[str]) -> Any: ...

    def encode_motion(self, features: Any, lengths: Any) -> Any: ...


def load_evaluator(path: str | Path, *, device: str = "cpu") -> Evaluator:
    """Load a text–motion evaluator from ``path``.

    Not implemented yet: raises ``ValueError`` naming ``path``.  (The official T2M
    evaluator is ``text_mot_match/model/finest.tar`` plus GloVe vectors and its network
    code; once that lands, it is loaded here.)
    """
    p = Path(path).expanduser()
    if not p.exists():
        raise ValueError(f"--evaluator {p}: not found")
    raise ValueError(f"--evaluator {p}: loading text–motion evaluators is not implemented yet "
                     "(the official T2M evaluator is not supported by this version); run without --evaluator "
                     "for the joint-space metrics, or pass an Evaluator object through the Python API")


def evaluator_metrics(text_emb: Any, gen_emb: Any, gt_emb: Any | None = None, *, diversity_pairs: int = 300,
                      batch: int = 32, generator: Any = None) -> dict[str, float]:
    """``fid`` (generated vs real), ``rp1..rp3`` and ``mm_dist`` (text vs generated motion)
    and ``diversity`` from evaluator embeddings ``[N, E]`` (row ``i``: one text and its motion).

    ``diversity_pairs`` is clipped to ``N``; R-Precision needs ``N >= batch`` (else NaN).
    """
    t, g = M._emb(text_emb, "text_emb"), M._emb(gen_emb, "gen_emb")
    rng = M._rng(generator)
    out: dict[str, float] = {}
    if gt_emb is not None:
        out["fid"] = M.frechet_distance(g, gt_emb)
    if t.shape[0] >= batch:
        rp = M.r_precision(t, g, top_k=3, batch=batch, generator=rng)
        out.update(rp1=float(rp[0]), rp2=float(rp[1]), rp3=float(rp[2]))
        out["mm_dist"] = M.matching_score(t, g, batch=batch)
    else:
        out.update(rp1=float("nan"), rp2=float("nan"), rp3=float("nan"), mm_dist=float("nan"))
    if g.shape[0] >= 2:
        out["diversity"] = M.diversity(g, n_pairs=min(int(diversity_pairs), g.shape[0]), generator=rng)
    return out


def to_numpy(x: Any) -> np.ndarray:
    if hasattr(x, "detach"):
        x = x.detach().cpu().float().numpy()
    return np.asarray(x, dtype=np.float64)
