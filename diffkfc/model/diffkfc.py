"""The DiffKFC denoiser X_θ(x_t, t, C, X^kf_0) (paper Fig. 2, Eq. 3).

Two halves:

* :meth:`DiffKFC.encode_condition` — the keyframe encoder (blue in Fig. 2). Tokens are
  ``Linear([where(M, X^kf, 0) ‖ M ‖ where(P, place, 0) ‖ P])`` per frame (``M`` the
  per-feature keyframe mask, so the network knows exactly which features are given; a
  per-frame mask is the same with all features of a keyframe set; ``place`` the 5
  placement channels — root x, z, height, heading sin, cos in the motion's canonical
  frame — and ``P`` the placed flag; the placement part only when
  ``config.placement``), plus the projected text embedding, plus a sinusoidal position
  encoding. Token layout per frame: ``D`` values, ``D`` mask, 5 placement, 1 flag. A stack of DMA blocks (Eq. 8) with valid-token dilation turns the
  sparse keyframes into a dense memory. It does not see the diffusion step: its
  :class:`Condition` is computed once per sample and reused at every denoising step.
* :meth:`DiffKFC.denoise` — the transformer decoder (orange). Tokens
  ``[y_t, y_c, Linear(x_t) + PE]``: self-attention over all of them (padding frames
  masked out as keys), cross-attention to the condition memory (memory mask = padding),
  FFN; a linear head predicts x0 for every frame. Outputs on padding frames are 0.

The decoder sees ``x_t`` on every frame, keyframe frames included; the loss (Eq. 3)
ignores the keyframe entries, and samplers put the given values back.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from .config import ModelConfig
from .dropout import SeededDropout, number_sites
from .keyframes import Keyframes
from .layers import Decoder, KeyframeEncoder, TimestepEmbedding, aligned_linear, sinusoidal_embedding

__all__ = ["DiffKFC", "Condition", "PLACEMENT_TOKENS"]

# Placement inputs per keyframe token: root x, z, height, heading sin, cos, and the placed
# flag (``diffkfc.data.PLACEMENT_CHANNELS`` + 1).
PLACEMENT_TOKENS = 6


@dataclass(frozen=True)
class Condition:
    """Output of the keyframe encoder, reused at every denoising step.

    Attributes:
        memory: ``[B, N, d]`` encoder tokens (cross-attention keys/values).
        memory_mask: bool ``[B, N]``, True where the decoder may attend (real frames);
            ``None`` after :meth:`DiffKFC.prepare_condition` with ``padded=False`` (every
            frame real: attention runs without a mask).
        text: ``[B, d]`` projected text token ``y_c``.
        kv: per decoder layer, the cross-attention ``(K, V)`` of ``memory`` (each
            ``[B, H, N, Dh]``), or ``None``: :meth:`DiffKFC.prepare_condition` computes them
            once per sample instead of once per step and layer.
    """

    memory: torch.Tensor
    memory_mask: torch.Tensor | None
    text: torch.Tensor
    kv: tuple[tuple[torch.Tensor, torch.Tensor], ...] | None = None

    @staticmethod
    def cat(*conds: "Condition") -> "Condition":
        """Concatenate along the batch (batched guided passes)."""
        if not conds:
            raise ValueError("Condition.cat needs at least one Condition")
        if all(c.memory_mask is None for c in conds):
            mask = None
        else:
            mask = torch.cat([c.memory_mask if c.memory_mask is not None else
                              torch.ones(c.memory.shape[:2], dtype=torch.bool, device=c.memory.device) for c in conds])
        kv = None
        if all(c.kv is not None for c in conds):
            kv = tuple((torch.cat([c.kv[i][0] for c in conds]), torch.cat([c.kv[i][1] for c in conds]))
                       for i in range(len(conds[0].kv)))
        return Condition(torch.cat([c.memory for c in conds]), mask, torch.cat([c.text for c in conds]), kv)

    def __getitem__(self, index) -> "Condition":
        kv = None if self.kv is None else tuple((k[index], v[index]) for k, v in self.kv)
        mask = None if self.memory_mask is None else self.memory_mask[index]
        return Condition(self.memory[index], mask, self.text[index], kv)

    def repeat(self, times: int) -> "Condition":
        """The batch repeated ``times`` (``[c0, c1, c0, c1, ...]``)."""
        return Condition.cat(*([self] * times))

    @property
    def batch_size(self) -> int:
        return self.memory.shape[0]


def _check_pad(pad_mask: torch.Tensor | None, b: int, n: int, device) -> torch.Tensor:
    if pad_mask is None:
        return torch.ones(b, n, dtype=torch.bool, device=device)
    if not isinstance(pad_mask, torch.Tensor) or pad_mask.dtype != torch.bool or pad_mask.shape != (b, n):
        raise ValueError(
            f"pad_mask must be a bool [B, N] = [{b}, {n}] tensor (True = real frame), "
            f"got {getattr(pad_mask, 'dtype', type(pad_mask).__name__)} {tuple(getattr(pad_mask, 'shape', ()))}"
        )
    return pad_mask.to(device)


class DiffKFC(nn.Module):
    """Keyframe-collaborated text-to-motion denoiser predicting x0.

    Args:
        config: the architecture (:class:`~diffkfc.model.config.ModelConfig`).
    """

    #: tokens the decoder puts before the frames (the diffusion step's and the text's)
    CONDITION_TOKENS = 2

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        if not isinstance(config, ModelConfig):
            raise TypeError(f"DiffKFC: config must be a ModelConfig, got {type(config).__name__}")
        self.config = config
        c = config
        d = c.d_model
        # feature extraction
        # [values·M ‖ M] (+ [placement·P ‖ P] for placed keyframes, see encode_condition)
        self.keyframe_embed = nn.Linear(2 * c.feature_dim + (PLACEMENT_TOKENS if c.placement else 0), d)
        self.text_embed = nn.Linear(c.text_dim, d)
        self.motion_embed = nn.Linear(c.feature_dim, d)
        self.time_embed = TimestepEmbedding(d_model=d)
        # keyframe encoder (blue) and decoder (orange)
        self.encoder = KeyframeEncoder(
            d_model=d, num_heads=c.num_heads, ffn_dim=c.ffn_dim, windows=c.windows, dropout=c.dropout,
            activation=c.activation,
        )
        self.decoder = Decoder(
            d_model=d, num_heads=c.num_heads, ffn_dim=c.ffn_dim, num_layers=c.decoder_layers, dropout=c.dropout,
            activation=c.activation, norm_first=c.norm_first,
        )
        self.head = nn.Linear(d, c.feature_dim)
        # one dropout module each for the encoder's and the decoder's input tokens (no state:
        # checkpoints of the one shared module load unchanged), so each has its own hash seed
        self.input_dropout = SeededDropout(c.dropout)
        self.token_dropout = SeededDropout(c.dropout)
        #: hash-dropout seeds a training step draws for this network (:mod:`diffkfc.model.dropout`)
        self.dropout_sites = number_sites(self)

    def num_parameters(self, trainable_only: bool = False) -> int:
        return sum(p.numel() for p in self.parameters() if p.requires_grad or not trainable_only)

    def _positions(self, n: int, device) -> torch.Tensor:
        """``[N, d]`` sinusoidal positions in the weights' dtype (a bf16 model stays bf16),
        kept per (N, device, dtype): a sampling step would otherwise rebuild them in ~10
        kernels at every call (at batch 1 the step is made of such small kernels)."""
        dtype = self.motion_embed.weight.dtype
        if torch.compiler.is_compiling():
            return sinusoidal_embedding(torch.arange(n, device=device), self.config.d_model).to(dtype)
        key = (n, torch.device(device), dtype)
        cache = self.__dict__.setdefault("_position_cache", {})
        out = cache.get(key)
        if out is None:
            if len(cache) >= 16:
                cache.clear()
            out = cache[key] = sinusoidal_embedding(torch.arange(n, device=device), self.config.d_model).to(dtype)
        return out

    def prepare_condition(self, cond: Condition, *, padded: bool = True) -> Condition:
        """``cond`` with every decoder layer's cross-attention K/V of the memory, computed
        once per sample (the memory does not depend on the diffusion step). ``padded=False``
        (the caller knows every frame is real, e.g. from the lengths on the host) drops the
        memory mask, so cross-attention runs without a mask (Flash / efficient SDPA).
        Run it under the same autocast as :meth:`denoise`. ``denoise`` gives the same result
        with or without it."""
        kv = self.decoder.project_memory(cond.memory)
        return Condition(cond.memory, cond.memory_mask if padded else None, cond.text, kv)

    # ------------------------------------------------------------------ encoder
    def encode_condition(self, text_emb: torch.Tensor, keyframes: Keyframes,
                         pad_mask: torch.Tensor | None = None, *,
                         dropout_seeds: torch.Tensor | None = None) -> Condition:
        """Keyframe encoder: text ``[B, E]`` + keyframes ``[B, N, D]`` → :class:`Condition`.

        Never sees the diffusion step. ``pad_mask`` ``[B, N]`` bool, True = real frame
        (default: all real). Keyframes on padding frames are ignored. ``dropout_seeds``: the
        training step's hash-dropout seeds, ``int32 [dropout_sites]`` (``None``: torch's dropout).
        """
        c = self.config
        if not isinstance(keyframes, Keyframes):
            raise TypeError(f"keyframes must be a Keyframes, got {type(keyframes).__name__}")
        b, n, dim = keyframes.values.shape
        if dim != c.feature_dim:
            raise ValueError(f"keyframes.values must be [B, N, {c.feature_dim}], got {tuple(keyframes.values.shape)}")
        if not isinstance(text_emb, torch.Tensor) or text_emb.shape != (b, c.text_dim):
            raise ValueError(
                f"text_emb must be [B, E] = [{b}, {c.text_dim}], got {tuple(getattr(text_emb, 'shape', ()))}"
            )
        device = self.keyframe_embed.weight.device
        pad = _check_pad(pad_mask, b, n, device)
        fmask = keyframes.feature_mask().to(device)
        values = keyframes.masked_values().to(device=device, dtype=self.keyframe_embed.weight.dtype)
        parts = [values, fmask.to(values.dtype)]
        if c.placement:
            placed = keyframes.placed_mask().to(device)
            parts += [keyframes.placement_or_zeros().to(device=device, dtype=values.dtype),
                      placed[..., None].to(values.dtype)]
        tokens = torch.cat(parts, dim=-1)
        text = self.text_embed(text_emb.to(device=device, dtype=self.text_embed.weight.dtype))  # y_c  [B, d]
        z0 = aligned_linear(tokens, self.keyframe_embed) + text[:, None, :] + self._positions(n, device)
        z0 = self.input_dropout(z0, dropout_seeds)
        valid = keyframes.frame_mask().to(device) & pad
        memory = self.encoder(z0, valid, pad, dropout_seeds)
        return Condition(memory=memory, memory_mask=pad, text=text)

    # ------------------------------------------------------------------ decoder
    def embed_timesteps(self, t: torch.Tensor) -> torch.Tensor:
        """The time token ``y_t`` ``[S, d]`` of integer steps ``t`` ``[S]`` (what :meth:`denoise`
        computes from its ``t``). A sampler embeds its whole step sequence once per call and
        passes rows of it as ``denoise(..., t_emb=)``: 8 small kernels fewer per step, ~3 % of
        the ~135 of a recorded batch-1 step by count (not timed)."""
        t = torch.as_tensor(t, device=self.motion_embed.weight.device)
        if t.dim() != 1 or t.dtype.is_floating_point:
            raise ValueError(f"t must be an integer [S] tensor, got {t.dtype} {tuple(t.shape)}")
        return self.time_embed(t)

    def denoise(self, x_t: torch.Tensor, t: torch.Tensor, cond: Condition,
                pad_mask: torch.Tensor | None = None, *, t_emb: torch.Tensor | None = None,
                dropout_seeds: torch.Tensor | None = None) -> torch.Tensor:
        """Decoder: predicted x0 ``[B, N, D]`` from ``x_t`` ``[B, N, D]``, steps ``t`` ``[B]`` and ``cond``.

        Padding frames (``pad_mask`` False) never influence real frames and come out 0.
        ``pad_mask=None``: every frame is real, and self-attention runs without a mask (SDPA's
        Flash / efficient kernels); cross-attention uses ``cond.memory_mask`` (``None`` after
        ``prepare_condition(padded=False)``) and ``cond.kv`` when present. ``t_emb``: the time
        tokens ``[B, d]`` of ``t`` from :meth:`embed_timesteps`, computed ahead (then ``t`` is
        only checked). ``dropout_seeds``: as for :meth:`encode_condition`.
        """
        c = self.config
        if not isinstance(x_t, torch.Tensor) or x_t.dim() != 3 or x_t.shape[-1] != c.feature_dim:
            raise ValueError(f"x_t must be [B, N, {c.feature_dim}], got {tuple(getattr(x_t, 'shape', ()))}")
        b, n, _ = x_t.shape
        if cond.memory.shape[:2] != (b, n):
            raise ValueError(f"cond is for [B, N] = {tuple(cond.memory.shape[:2])}, x_t is [{b}, {n}, ...]")
        t = torch.as_tensor(t, device=x_t.device)
        if t.dim() == 0:
            t = t.expand(b)
        if t.shape != (b,) or t.dtype.is_floating_point:
            raise ValueError(f"t must be an integer [B] = [{b}] tensor, got {t.dtype} {tuple(t.shape)}")
        device = self.motion_embed.weight.device
        pad = None if pad_mask is None else _check_pad(pad_mask, b, n, device)
        if t_emb is None:
            y_t = self.time_embed(t.to(device))  # [B, d]
        elif isinstance(t_emb, torch.Tensor) and t_emb.shape == (b, c.d_model):
            y_t = t_emb
        else:
            raise ValueError(f"t_emb must be [B, d] = [{b}, {c.d_model}] (embed_timesteps), "
                             f"got {tuple(getattr(t_emb, 'shape', ()))}")
        frames = aligned_linear(x_t.to(device=device, dtype=self.motion_embed.weight.dtype), self.motion_embed)
        frames = frames + self._positions(n, device)
        tokens = torch.cat([y_t[:, None].to(frames.dtype), cond.text[:, None].to(frames.dtype), frames], dim=1)
        tokens = self.token_dropout(tokens, dropout_seeds)
        lead = self.CONDITION_TOKENS
        key_mask = None if pad is None else torch.cat([torch.ones(b, lead, dtype=torch.bool, device=device), pad], dim=1)
        h = self.decoder(tokens, key_mask, cond.memory, cond.memory_mask, cond.kv, dropout_seeds)
        out = aligned_linear(h[:, lead:], self.head)
        return out if pad is None else out.masked_fill(~pad[..., None], 0.0)

    def forward(self, x_t: torch.Tensor, t: torch.Tensor, text_emb: torch.Tensor, keyframes: Keyframes,
                pad_mask: torch.Tensor | None = None, *, dropout_seeds: torch.Tensor | None = None) -> torch.Tensor:
        """``denoise(x_t, t, encode_condition(text_emb, keyframes, pad_mask), pad_mask)``;
        ``dropout_seeds``: the training step's hash-dropout seeds (:mod:`diffkfc.model.dropout`)."""
        cond = self.encode_condition(text_emb, keyframes, pad_mask, dropout_seeds=dropout_seeds)
        return self.denoise(x_t, t, cond, pad_mask, dropout_seeds=dropout_seeds)
