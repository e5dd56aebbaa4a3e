"""Text–motion evaluators for FID, R-Precision, Diversity and MultiModality (T2M protocol).

An evaluator embeds texts and motions in a shared space (the official T2M evaluator of
Guo et al. 2022 for HumanML3D / KIT).  Anything with the two methods of
:class:`Evaluator` works with :func:`evaluator_metrics` and ``diffkfc eval``.

diffkfc ships a small contrastive evaluator trained on the embedded DeepMimic clips
(:mod:`diffkfc.metrics.contrastive`, ``diffkfc/assets/evaluator``), used by ``diffkfc eval``
on data of its skeleton (SPEC §6); :func:`load_evaluator` reads evaluators of that format.
``t2m:DIR`` / ``kit:DIR`` load the official T2M evaluator (``finest.tar`` + GloVe) from
the benchmark's files (:mod:`diffkfc.metrics.t2m`).
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Protocol, Sequence, runtime_checkable

import numpy as np

from . import motion as M

__all__ = ["Evaluator", "load_evaluator", "builtin_evaluator", "evaluator_metrics", "NO_EVALUATOR_NOTE", "BUILTIN_NOTE"]

NO_EVALUATOR_NOTE = (
    "FID / R-Precision / Diversity: n/a, since they need a text–motion evaluator (--evaluator DIR); the "
    "shipped one covers the embedded DeepMimic skeleton only; for HumanML3D / KIT pass --evaluator t2m:DIR (the official T2M evaluator)."
)


@runtime_checkable
class Evaluator(Protocol):
    """``encode_text(texts) -> [B, E]``; ``encode_motion(features [B, N, F] un-normalised,
    lengths [B]) -> [B, E]`` (numpy or torch)."""

    def encode_text(self, texts: Sequence[str]) -> Any: ...

    def encode_motion(self, features: Any, lengths: Any) -> Any: ...


BUILTIN_DIR = Path(__file__).resolve().parent.parent / "assets" / "evaluator"


def load_evaluator(path: str | Path, *, device: str = "cpu") -> Evaluator:
    """Load a text–motion evaluator from ``path``: a directory written by
    :meth:`diffkfc.metrics.contrastive.ContrastiveEvaluator.save`, ``"builtin"`` for the
    shipped one, or ``"t2m:DIR"`` / ``"kit:DIR"`` for the official T2M evaluator's files
    (:func:`diffkfc.metrics.t2m.load_t2m_evaluator`). Anything else raises ``ValueError``
    naming ``path``.
    """
    from .contrastive import FORMAT, load_contrastive_evaluator

    for prefix in ("t2m:", "kit:"):
        if str(path).startswith(prefix):
            from .t2m import load_t2m_evaluator

            return load_t2m_evaluator(str(path)[len(prefix):], dataset=prefix[:-1], device=device)
    if str(path) == "builtin":
        return load_contrastive_evaluator(BUILTIN_DIR, device=device)
    p = Path(path).expanduser()
    if not p.exists():
        raise ValueError(f"--evaluator {p}: not found")
    if p.suffix == ".tar" or (p.is_dir() and any(p.rglob("finest.tar"))):
        raise ValueError(f"--evaluator {p}: for the official T2M evaluator (finest.tar) pass --evaluator t2m:DIR "
                         "(or kit:DIR), DIR holding t2m/text_mot_match/model/finest.tar and glove/")
    cfg = p / "config.json"
    if p.is_dir() and cfg.is_file():
        return load_contrastive_evaluator(p, device=device)
    raise ValueError(f"--evaluator {p}: not an evaluator directory (expected config.json with format {FORMAT!r} "
                     "and weights.safetensors)")


def builtin_evaluator(skeleton: str, feature_dim: int, *, device: str = "cpu") -> Evaluator | None:
    """The shipped contrastive evaluator if it was trained on data of ``skeleton`` with
    ``feature_dim`` features, else None."""
    import json

    cfg = BUILTIN_DIR / "config.json"
    if not cfg.is_file():
        return None
    meta = json.loads(cfg.read_text()).get("config", {})
    if meta.get("skeleton") != skeleton or int(meta.get("feature_dim", -1)) != int(feature_dim):
        return None
    return load_evaluator("builtin", device=device)


BUILTIN_NOTE = ("FID / R-Precision / MM-Dist / Diversity: diffkfc's contrastive evaluator trained on the embedded "
                "DeepMimic clips' train split (so held-out scores are near chance; see its README); use these to compare "
                "methods on this data, not against numbers "
                "from the official T2M evaluator.")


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
