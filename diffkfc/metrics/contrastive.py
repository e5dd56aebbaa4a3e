"""A small contrastive text–motion evaluator (SPEC §6), for FID / R-Precision / Diversity
where the official T2M evaluator is not available.

Same protocol as the T2M evaluator of Guo et al. (2022): texts and motions are embedded
in one space; R-Precision ranks 32 candidate texts per motion by distance; FID compares
the embedding statistics of generated and real motions. The networks are small:

* text: a caption embedding from a diffkfc text encoder (``hash`` by default: no weights,
  deterministic everywhere) → MLP → unit vector;
* motion: raw features, normalised with the stored Mean/Std → two stride-2 temporal
  convolutions (as T2M's movement encoder) → bidirectional GRU → mean over the real
  frames → linear → unit vector.

Trained with a symmetric InfoNCE loss in which every pair from the same clip (mirrored
copies included: they share captions) counts as positive. Embeddings are unit vectors,
so Euclidean ranking equals cosine ranking.

A trained evaluator is a directory: ``config.json`` (``format`` =
``diffkfc.contrastive_evaluator``) and ``weights.safetensors`` (network + Mean/Std).
Train one with::

    python -m diffkfc.metrics.contrastive --data DIR --out DIR [--steps 3000] [--split all]

Scores from it compare methods on the same data; they are not comparable with numbers
from the official evaluator.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

__all__ = ["ContrastiveConfig", "ContrastiveEvaluator", "train_contrastive_evaluator", "load_contrastive_evaluator",
           "FORMAT"]

FORMAT = "diffkfc.contrastive_evaluator"
VERSION = 1


@dataclass(frozen=True)
class ContrastiveConfig:
    feature_dim: int
    text_encoder: str = "hash"
    text_dim: int = 64
    hidden: int = 128
    embed_dim: int = 64
    skeleton: str = ""

    def __post_init__(self) -> None:
        for name in ("feature_dim", "text_dim", "hidden", "embed_dim"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"ContrastiveConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.hidden % 2:
            raise ValueError(f"ContrastiveConfig.hidden must be even (bidirectional GRU), got {self.hidden}")


def _pool_lengths(lengths: torch.Tensor) -> torch.Tensor:
    """Frames left after two stride-2 convolutions of kernel 4, padding 1 (``n // 4``, at least 1)."""
    return torch.clamp(lengths // 4, min=1)


class ContrastiveEvaluator(nn.Module):
    """Text and motion encoders of the contrastive evaluator; implements
    :class:`diffkfc.metrics.evaluator.Evaluator` (``encode_text``, ``encode_motion``)."""

    def __init__(self, config: ContrastiveConfig, mean: np.ndarray | torch.Tensor, std: np.ndarray | torch.Tensor):
        super().__init__()
        c = config
        self.config = c
        mean, std = torch.as_tensor(np.asarray(mean), dtype=torch.float32), torch.as_tensor(np.asarray(std), dtype=torch.float32)
        if mean.shape != (c.feature_dim,) or std.shape != (c.feature_dim,):
            raise ValueError(f"mean / std must be [{c.feature_dim}], got {tuple(mean.shape)} / {tuple(std.shape)}")
        if not bool((std > 0).all()):
            raise ValueError("std must be > 0")
        self.register_buffer("mean", mean)
        self.register_buffer("std", std)
        self.text_mlp = nn.Sequential(nn.Linear(c.text_dim, c.hidden), nn.LeakyReLU(0.2), nn.Linear(c.hidden, c.embed_dim))
        self.conv = nn.Sequential(
            nn.Conv1d(c.feature_dim, c.hidden, 4, stride=2, padding=1), nn.LeakyReLU(0.2),
            nn.Conv1d(c.hidden, c.hidden, 4, stride=2, padding=1), nn.LeakyReLU(0.2),
        )
        self.gru = nn.GRU(c.hidden, c.hidden // 2, batch_first=True, bidirectional=True)
        self.motion_out = nn.Linear(c.hidden, c.embed_dim)
        self._text_encoder = None

    # ------------------------------------------------------------------ encoders
    @property
    def text_encoder(self):
        if self._text_encoder is None:
            from diffkfc.model.text import make_text_encoder

            kw = {"dim": self.config.text_dim} if self.config.text_encoder == "hash" else {}
            self._text_encoder = make_text_encoder(self.config.text_encoder, **kw)
            if self._text_encoder.dim != self.config.text_dim:
                raise ValueError(f"text encoder {self.config.text_encoder!r} gives {self._text_encoder.dim}-dim "
                                 f"embeddings, the evaluator expects {self.config.text_dim}")
        return self._text_encoder

    def embed_text(self, text_emb: torch.Tensor) -> torch.Tensor:
        return F.normalize(self.text_mlp(text_emb), dim=-1)

    def embed_motion(self, x_norm: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
        """``x_norm [B, N, F]`` normalised features, ``lengths [B]`` → ``[B, E]`` unit vectors."""
        h = self.conv(x_norm.transpose(1, 2)).transpose(1, 2)  # [B, N // 4, H]
        h, _ = self.gru(h)
        n_out = _pool_lengths(lengths.to(h.device)).clamp(max=h.shape[1])
        mask = (torch.arange(h.shape[1], device=h.device)[None] < n_out[:, None]).to(h.dtype)
        pooled = (h * mask[..., None]).sum(1) / n_out[:, None].to(h.dtype)
        return F.normalize(self.motion_out(pooled), dim=-1)

    @torch.no_grad()
    def encode_text(self, texts: Sequence[str]) -> torch.Tensor:
        if isinstance(texts, str):
            raise TypeError("encode_text: texts must be a list of str, got a single str")
        dev = self.mean.device
        return self.embed_text(self.text_encoder.encode(list(texts)).to(dev)).cpu()

    @torch.no_grad()
    def encode_motion(self, features, lengths) -> torch.Tensor:
        """``features [B, N, F]`` raw (un-normalised) features, ``lengths [B]``."""
        x = torch.as_tensor(features, dtype=torch.float32, device=self.mean.device)
        n = torch.as_tensor(lengths, dtype=torch.int64, device=self.mean.device)
        if x.dim() != 3 or x.shape[-1] != self.config.feature_dim:
            raise ValueError(f"encode_motion: features must be [B, N, {self.config.feature_dim}], got {tuple(x.shape)}")
        if n.shape != (x.shape[0],) or bool((n < 1).any()) or bool((n > x.shape[1]).any()):
            raise ValueError(f"encode_motion: lengths must be [B] = [{x.shape[0]}] in [1, N={x.shape[1]}]")
        pad = (torch.arange(x.shape[1], device=x.device)[None] < n[:, None]).to(x.dtype)[..., None]
        xn = (x - self.mean) / self.std * pad
        return self.embed_motion(xn, n).cpu()

    # ------------------------------------------------------------------ io
    def save(self, out: str | Path, *, extra: dict | None = None) -> Path:
        from safetensors.torch import save_file

        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        state = {k: v.detach().cpu().contiguous() for k, v in self.state_dict().items()}
        save_file(state, str(out / "weights.safetensors"))
        cfg = {"format": FORMAT, "version": VERSION, "config": asdict(self.config), **(extra or {})}
        (out / "config.json").write_text(json.dumps(cfg, indent=1) + "\n")
        return out


def load_contrastive_evaluator(path: str | Path, *, device: str | torch.device = "cpu") -> ContrastiveEvaluator:
    """Load an evaluator written by :meth:`ContrastiveEvaluator.save`; ``ValueError`` naming
    the file if anything is missing or does not match."""
    from safetensors.torch import load_file

    p = Path(path).expanduser()
    cfg_path, w_path = p / "config.json", p / "weights.safetensors"
    for f in (cfg_path, w_path):
        if not f.is_file():
            raise ValueError(f"--evaluator {p}: {f.name} not found")
    try:
        meta = json.loads(cfg_path.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{cfg_path}: not valid JSON ({exc})") from None
    if meta.get("format") != FORMAT:
        raise ValueError(f"{cfg_path}: format is {meta.get('format')!r}, expected {FORMAT!r}")
    if int(meta.get("version", -1)) > VERSION:
        raise ValueError(f"{cfg_path}: version {meta.get('version')} is newer than this diffkfc reads ({VERSION})")
    try:
        config = ContrastiveConfig(**meta["config"])
    except (KeyError, TypeError) as exc:
        raise ValueError(f"{cfg_path}: bad 'config' ({exc})") from None
    try:
        state = load_file(str(w_path))
    except Exception as exc:  # safetensors raises its own error types
        raise ValueError(f"{w_path}: cannot be read ({exc})") from None
    for k in ("mean", "std"):
        if k not in state:
            raise ValueError(f"{w_path}: tensor {k!r} missing")
    model = ContrastiveEvaluator(config, state["mean"].numpy(), state["std"].numpy())
    try:
        model.load_state_dict(state)
    except RuntimeError as exc:
        raise ValueError(f"{w_path}: weights do not match {cfg_path.name} ({str(exc).splitlines()[0]})") from None
    return model.to(device).eval()


# ----------------------------------------------------------------------------- training


def _clip_class(name: str) -> str:
    """Clips and their mirrored copies (``M_`` prefix) share captions: one class."""
    return name[2:] if name.startswith("M_") else name


def contrastive_loss(t: torch.Tensor, m: torch.Tensor, classes: Sequence[str], temperature: float = 0.1) -> torch.Tensor:
    """Symmetric multi-positive InfoNCE over ``t, m [B, E]`` unit vectors; pairs with the
    same class are positives."""
    ids = {c: i for i, c in enumerate(dict.fromkeys(classes))}
    lab = torch.tensor([ids[c] for c in classes], device=t.device)
    pos = (lab[:, None] == lab[None, :]).to(t.dtype)
    logits = t @ m.T / temperature

    def one_side(lg):
        logp = lg.log_softmax(-1)
        return -(torch.logsumexp(logp.masked_fill(pos == 0, -math.inf), -1)).mean()

    return 0.5 * (one_side(logits) + one_side(logits.T))


def train_contrastive_evaluator(data: str | Path, out: str | Path | None = None, *, split: str = "all",
                                steps: int = 3000, batch_size: int = 32, lr: float = 1e-3, seed: int = 0,
                                text_encoder: str = "hash", text_dim: int = 64, hidden: int = 128,
                                embed_dim: int = 64, device: str = "cpu", progress: bool = True,
                                log_every: int = 500) -> ContrastiveEvaluator:
    """Train on a HumanML3D-format directory (random crops, random captions); save to ``out``
    if given. Returns the evaluator (eval mode)."""
    from diffkfc.data import MotionDataset, collate_motions

    if steps < 1 or batch_size < 2:
        raise ValueError(f"steps must be >= 1 and batch_size >= 2, got {steps} and {batch_size}")
    torch.manual_seed(seed)
    ds = MotionDataset(data, split, normalize=True, random_crop=True, seed=seed)
    if text_encoder != "hash":
        from diffkfc.model.text import make_text_encoder

        text_dim = make_text_encoder(text_encoder).dim
    cfg = ContrastiveConfig(feature_dim=int(ds.feature_dim), text_encoder=text_encoder, text_dim=text_dim,
                            hidden=hidden, embed_dim=embed_dim, skeleton=ds.skeleton.name)
    model = ContrastiveEvaluator(cfg, ds.mean, ds.std).to(device)
    opt = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)
    rng = np.random.default_rng(seed)
    it = range(steps)
    if progress:
        try:
            from tqdm.auto import tqdm

            it = tqdm(it, desc="contrastive evaluator", unit="step")
        except ImportError:
            pass
    model.train()
    loss_v = float("nan")
    for step in it:
        items = [ds[int(i)] for i in rng.integers(len(ds), size=batch_size)]
        mb = collate_motions(items)
        temb = model.text_encoder.encode(mb.texts).to(device)
        t = model.embed_text(temb)
        m = model.embed_motion(mb.features.to(device), mb.lengths.to(device))
        loss = contrastive_loss(t, m, [_clip_class(n) for n in mb.names])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        loss_v = float(loss.detach())
        if progress and hasattr(it, "set_postfix"):
            it.set_postfix(loss=f"{loss_v:.3f}")
        elif log_every and (step + 1) % log_every == 0:
            print(f"step {step + 1}: loss {loss_v:.4f}", file=sys.stderr)
    model.eval()
    if out is not None:
        model.save(out, extra={"train": {"data": Path(data).name, "split": split, "steps": steps,
                                         "batch_size": batch_size, "lr": lr, "seed": seed,
                                         "final_loss": round(loss_v, 5)}})
    return model.cpu()


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description="Train the contrastive text–motion evaluator (diffkfc eval --evaluator DIR).")
    p.add_argument("--data", required=True, help="HumanML3D-format directory")
    p.add_argument("--out", required=True, help="output directory (config.json + weights.safetensors)")
    p.add_argument("--split", default="all")
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--text-encoder", default="hash", choices=["hash", "minilm"])
    p.add_argument("--device", default="cpu")
    args = p.parse_args(argv)
    train_contrastive_evaluator(args.data, args.out, split=args.split, steps=args.steps, batch_size=args.batch_size,
                                lr=args.lr, seed=args.seed, text_encoder=args.text_encoder, device=args.device)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
