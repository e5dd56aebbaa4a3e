"""Building blocks of the DiffKFC network: positional/timestep embeddings, the DMA
keyframe encoder (paper Eq. 6–8) and the transformer decoder.

All attention goes through :func:`diffkfc.ops.dilated_mask_attention` (encoder) or
:func:`torch.nn.functional.scaled_dot_product_attention` (decoder); q, k and v come from
one projection, so under autocast they always share a dtype.
"""
from __future__ import annotations

import math
import os

import torch
import torch.nn.functional as F
from torch import nn

from .. import ops
from ..ops.choice import forced_backend as _forced_backend
from ..switches import env_switch
from .config import GLOBAL_WINDOW
from .dropout import SeededDropout, SeededSequential

__all__ = ["aligned_linear", "padded_linear", "fused_norm_enabled", "sdpa_backends", "SDPA_BACKENDS", "sdpa_key_mask",
           "sdpa_mask_kind", "SDPA_MASKS", "bf16_residual", "split_projections", "train_attention", "TRAIN_ATTENTIONS",
           "sinusoidal_embedding", "TimestepEmbedding", "DMABlock", "KeyframeEncoder", "DecoderLayer", "Decoder"]


def sinusoidal_embedding(positions: torch.Tensor, dim: int, max_period: float = 10000.0) -> torch.Tensor:
    """Transformer sinusoidal encoding (Vaswani et al.): ``[..., dim]`` float32, sin on even, cos on odd channels
    (an odd ``dim`` leaves the last channel 0)."""
    half = dim // 2
    angles = positions.to(torch.float32)[..., None] * _frequencies(half, max_period, positions.device)
    out = torch.stack([torch.sin(angles), torch.cos(angles)], dim=-1).flatten(-2)  # sin, cos interleaved
    return F.pad(out, (0, 1)) if dim % 2 else out


def _frequencies(half: int, max_period: float, device: torch.device) -> torch.Tensor:
    """``exp(-ln(max_period) · i / half)`` for ``i < half``, float32, kept per device (a
    sampling step would otherwise rebuild it in three kernels at every call)."""
    if torch.compiler.is_compiling():
        return _frequencies_of(half, max_period, device)
    key = (half, float(max_period), device)
    out = _FREQUENCIES.get(key)
    if out is None:
        out = _FREQUENCIES[key] = _frequencies_of(half, max_period, device)
    return out


def _frequencies_of(half: int, max_period: float, device: torch.device) -> torch.Tensor:
    return torch.exp(-math.log(max_period) * torch.arange(half, device=device, dtype=torch.float32) / half)


_FREQUENCIES: dict = {}


def fused_norm_enabled(x: torch.Tensor, training: bool = False) -> bool:
    """Whether the decoder fuses its residual adds with the LayerNorms after them
    (:mod:`diffkfc.triton.norm`): by default on CUDA (measured on an H200, ``paper``,
    batch 512: 3.92 → 3.30 ms per motion, ``benchmarks/RESULTS.md``) for inputs of at least
    :data:`FUSED_NORM_MIN_ROWS` rows (a Triton launch from Python costs more than the eager
    pair saves on a few rows: batch 1 eager took 230 ms unfused, 436 ms fused; recorded as a
    CUDA graph, 51.9 and 51.1 — decided by the rows alone, so that a recorded loop gives
    what the eager one gives, bit for bit), where nothing needs it
    unfused: no autograd (sampling), dropout off, not under ``torch.compile`` (Inductor fuses
    these itself), not under the pure-PyTorch ``reference`` backend, with Triton importable.
    ``DIFFKFC_FUSED_NORM=0`` turns it off; ``=1`` turns it on whatever the rows, also for
    CPU tensors under ``TRITON_INTERPRET=1`` (tests)."""
    setting = os.environ.get("DIFFKFC_FUSED_NORM", "")
    if setting not in ("", "0", "1"):
        raise ValueError(f"DIFFKFC_FUSED_NORM must be 0 or 1, got {setting!r}")
    if setting == "0" or training or torch.is_grad_enabled():
        return False
    if torch.compiler.is_compiling() or _forced_backend() == "reference":
        return False
    interpreted = setting == "1" and x.device.type == "cpu" and os.environ.get("TRITON_INTERPRET") == "1"
    if not (x.is_cuda or interpreted):
        return False
    if setting == "" and x.numel() < FUSED_NORM_MIN_ROWS * x.shape[-1]:
        return False
    if x.dtype not in (torch.float32, torch.float16, torch.bfloat16):
        return False
    global _FUSED_NORM_OK
    if _FUSED_NORM_OK is None:
        try:
            import diffkfc.triton.norm  # noqa: F401
            _FUSED_NORM_OK = True
        except Exception:  # triton missing or broken: the eager path
            _FUSED_NORM_OK = False
    return _FUSED_NORM_OK


_FUSED_NORM_OK: bool | None = None
FUSED_NORM_MIN_ROWS = 8192  # ~20 motions of 196 frames with two guidance passes


def aligned_linear(x: torch.Tensor, layer: nn.Linear) -> torch.Tensor:
    """``layer(x)``, on CUDA with an odd input or output size zero-padded to a multiple of 8.

    cuBLAS takes its Hopper GEMM kernels only for 16-byte aligned rows; at a feature size of
    263 (HumanML3D) it falls back to an sm75 kernel, measured 0.73 ms for each of the
    denoiser's two such products at 1024 rows × 196 frames in bf16 on an H100 (the aligned
    products of the same size take ~0.1 ms). The padding adds zeros only: the same sums.
    """
    out_f, in_f = layer.weight.shape
    if not x.is_cuda or not (in_f % 8 or out_f % 8):
        return layer(x)
    return padded_linear(x, layer)


def padded_linear(x: torch.Tensor, layer: nn.Linear, multiple: int = 8) -> torch.Tensor:
    """``layer(x)`` computed with both sizes zero-padded to a multiple of ``multiple``
    (:func:`aligned_linear` on any device). Without autograd the padded weight and bias are
    kept on the layer until the weights change (sampling pads them once, not per step)."""
    w, b = layer.weight, layer.bias
    out_f, in_f = w.shape
    pin, pout = (-in_f) % multiple, (-out_f) % multiple
    if pin:
        x = F.pad(x, (0, pin))
    if pin or pout:
        w, b = _padded_weights(layer, pin, pout)
    y = F.linear(x, w, b)
    return y[..., :out_f] if pout else y


def _padded_weights(layer: nn.Linear, pin: int, pout: int) -> tuple[torch.Tensor, torch.Tensor | None]:
    w, b = layer.weight, layer.bias
    # kept only for weights that track in-place changes: an inference tensor (a bf16 copy of
    # the model made in inference mode) has no version counter, and its padding is redone
    cache = not (torch.is_grad_enabled() and (w.requires_grad or (b is not None and b.requires_grad))) \
        and not torch.compiler.is_compiling() and not w.is_inference() and not (b is not None and b.is_inference())
    key = (w.data_ptr(), w._version, w.dtype, w.device, None if b is None else (b.data_ptr(), b._version), pin,
           pout) if cache else None
    kept = layer.__dict__.get("_diffkfc_padded") if cache else None
    if kept is not None and kept[0] == key:
        return kept[1], kept[2]
    wp = F.pad(w, (0, pin, 0, pout))
    bp = None if b is None else F.pad(b, (0, pout))
    if cache:
        layer.__dict__["_diffkfc_padded"] = (key, wp.detach(), None if bp is None else bp.detach())
    return wp, bp


def _activation(name: str) -> nn.Module:
    return nn.GELU() if name == "gelu" else nn.ReLU()


class TimestepEmbedding(nn.Module):
    """MDM's timestep embedder: sinusoidal encoding of ``t`` followed by Linear–SiLU–Linear."""

    def __init__(self, *, d_model: int) -> None:
        super().__init__()
        self.d_model = d_model
        self.mlp = nn.Sequential(nn.Linear(d_model, d_model), nn.SiLU(), nn.Linear(d_model, d_model))

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        return self.mlp(sinusoidal_embedding(t, self.d_model).to(self.mlp[0].weight.dtype))


# ----------------------------------------------------------------------------- encoder


class DMABlock(nn.Module):
    """One dilated-mask-attention block (paper Eq. 8), no LayerNorm, no residual:

    ``Z' = FC([DMA(Z) ‖ Z])``, ``Z_out = MLP(Z')``.

    DMA is multi-head attention whose keys are restricted to the ``valid`` tokens within
    ``window`` frames of the query (Eq. 6–7); a query with no such key gets 0, so the FC
    still sees the token itself through the concatenation.

    ``backend``: ``None`` (the automatic choice), or the name of a backend this block's
    attention is forced to (:func:`diffkfc.ops.backend`), e.g. ``"triton"`` for the later
    blocks, which see dense tokens once the keyframes are dilated
    (``benchmarks/bench_sample.py --triton-from-block``). For eager calls and the sampler's
    recorded CUDA graphs; not for ``torch.compile`` (it does not trace the forcing context).
    """

    def __init__(self, *, d_model: int, num_heads: int, ffn_dim: int, window: int, dropout: float = 0.0,
                 activation: str = "gelu") -> None:
        super().__init__()
        self.num_heads = num_heads
        self.window = int(window)
        self.backend: str | None = None
        self.qkv = nn.Linear(d_model, 3 * d_model)
        self.fc = nn.Linear(2 * d_model, d_model)
        self.mlp = SeededSequential(
            nn.Linear(d_model, ffn_dim), _activation(activation), SeededDropout(dropout), nn.Linear(ffn_dim, d_model)
        )

    def resolved_window(self, n: int) -> int:
        return max(n - 1, 0) if self.window == GLOBAL_WINDOW else self.window

    @property
    def is_global(self) -> bool:
        return self.window == GLOBAL_WINDOW

    def forward(self, z: torch.Tensor, valid: torch.Tensor, seeds: torch.Tensor | None = None) -> torch.Tensor:
        """``seeds``: the step's hash-dropout seeds (:mod:`diffkfc.model.dropout`), or ``None``."""
        b, n, d = z.shape
        h = self.num_heads
        q, k, v = self.qkv(z).view(b, n, 3, h, d // h).permute(2, 0, 3, 1, 4).unbind(0)  # each [B, H, N, Dh]
        # a global block passes a constant span (the op clamps it to N - 1), not N - 1: under
        # torch.compile with dynamic lengths N - 1 is symbolic, and as the window it made every
        # padded length compile a graph of its own
        window = ops.GLOBAL_SPAN if self.is_global else self.window
        if self.backend is None:
            att = ops.dilated_mask_attention(q, k, v, valid, window)  # [B, H, N, Dh]
        else:
            with ops.backend(self.backend):
                att = ops.dilated_mask_attention(q, k, v, valid, window)
        # [att | z] in one copy: both as [B, N, H, Dh] heads, concatenated over the heads
        z_cat = torch.cat([att.transpose(1, 2), z.to(att.dtype).reshape(b, n, h, d // h)], dim=2).view(b, n, 2 * d)
        return self.mlp(self.fc(z_cat), seeds)


class KeyframeEncoder(nn.Module):
    """Stack of :class:`DMABlock` with a global skip (output = ``Z_L + Z_0``).

    Block ``k`` attends over ``valid_k``: ``valid_0`` is the keyframe frame-mask (and the
    padding mask), and after each block ``valid_{k+1} = dilate_mask(valid_k, window_k,
    pad)`` — the invalid neighbours a block just filled in become valid for the next
    (paper Fig. 3). Padding never becomes valid.
    """

    def __init__(self, *, d_model: int, num_heads: int, ffn_dim: int, windows: tuple[int, ...], dropout: float = 0.0,
                 activation: str = "gelu") -> None:
        super().__init__()
        self.blocks = nn.ModuleList(
            DMABlock(d_model=d_model, num_heads=num_heads, ffn_dim=ffn_dim, window=w, dropout=dropout,
                     activation=activation)
            for w in windows
        )

    def forward(self, z0: torch.Tensor, valid: torch.Tensor, pad: torch.Tensor,
                seeds: torch.Tensor | None = None) -> torch.Tensor:
        z = z0
        valid = valid & pad
        last = len(self.blocks) - 1
        for i, block in enumerate(self.blocks):
            z = block(z, valid, seeds)
            if i == last:  # (the last block's dilation would feed nothing)
                break
            if block.is_global:  # dilation by N - 1: every real frame, once any token is valid
                valid = valid.any(-1, keepdim=True) & pad
            else:
                valid = ops.dilate_mask(valid, block.window, pad)
        return z + z0.to(z.dtype)


# ----------------------------------------------------------------------------- decoder


SDPA_MASKS = ("bool", "bias")


def sdpa_mask_kind() -> str:
    """How the decoder hands its key mask to SDPA (``DIFFKFC_SDPA_MASK``): ``bool`` (the
    default, a boolean ``attn_mask``) or ``bias`` (an additive ``0 / -inf`` float mask in the
    attention's dtype; the same scores, since ``s + 0`` is exact and ``s - inf`` is what the
    boolean mask gives). A knob for measuring the two, not a default (``benchmarks/RESULTS.md``)."""
    kind = os.environ.get("DIFFKFC_SDPA_MASK") or "bool"
    if kind not in SDPA_MASKS:
        raise ValueError(f"DIFFKFC_SDPA_MASK must be one of {SDPA_MASKS}, got {kind!r}")
    return kind


def sdpa_key_mask(key_mask: torch.Tensor | None, dtype: torch.dtype | None = None) -> torch.Tensor | None:
    """A key mask ``[B, S]`` (True = attend) as SDPA's ``attn_mask`` ``[B, 1, 1, S]``: boolean,
    or with ``dtype`` given and :func:`sdpa_mask_kind` ``bias``, additive (0 / -inf) in that
    dtype. ``None`` (no padding) stays ``None``, so SDPA may take its Flash / efficient kernels.

    Rows whose keys are all masked (cross-attention to an all-padding memory) would be
    NaN; such rows attend everything instead (no host sync; real inputs never hit it).
    """
    if key_mask is None:
        return None
    mask = key_mask[:, None, None, :] | ~key_mask.any(-1)[:, None, None, None]
    if dtype is None or not dtype.is_floating_point or sdpa_mask_kind() == "bool":
        return mask
    return torch.zeros(mask.shape, dtype=dtype, device=mask.device).masked_fill_(~mask, float("-inf"))


def _attention_dtype(x: torch.Tensor) -> torch.dtype:
    """The dtype the decoder's attention computes in: autocast's where it is on, else ``x``'s."""
    kind = x.device.type
    if kind in ("cuda", "cpu") and torch.is_autocast_enabled(kind):
        return torch.get_autocast_dtype(kind)
    return x.dtype


SDPA_BACKENDS = ("flash", "efficient", "cudnn", "math")


def sdpa_backends() -> tuple[str, ...] | None:
    """The SDPA kernels the decoder may use (``DIFFKFC_SDPA``: a comma-separated subset of
    :data:`SDPA_BACKENDS`; unset = PyTorch's own choice, which takes cuDNN's attention first
    on Hopper in bf16). A knob for measuring the choice (at batch 1 a step's 16 attention
    calls are latency, not FLOPs), not a default."""
    setting = os.environ.get("DIFFKFC_SDPA", "")
    if not setting:
        return None
    names = tuple(n.strip() for n in setting.split(",") if n.strip())
    bad = [n for n in names if n not in SDPA_BACKENDS]
    if bad or not names:
        raise ValueError(f"DIFFKFC_SDPA must be a comma-separated subset of {SDPA_BACKENDS}, got {setting!r}")
    return names


TRAIN_ATTENTIONS = ("sdpa", "triton")


def train_attention() -> str:
    """Which kernels run the decoder's attention while training with dropout on a GPU
    (``DIFFKFC_TRAIN_ATTENTION``): ``sdpa`` (the default: PyTorch's choice, cuDNN's attention
    on Hopper) or ``triton`` (:func:`diffkfc.triton.attention.key_masked_attention`: the
    boolean key mask and the attention dropout drawn in its kernels; the same mathematics,
    another random stream; heads up to 128 wide). Sampling and evaluation (no dropout) and the
    pure-PyTorch path (``DIFFKFC_BACKEND=reference``) always take SDPA."""
    kind = os.environ.get("DIFFKFC_TRAIN_ATTENTION") or "sdpa"
    if kind not in TRAIN_ATTENTIONS:
        raise ValueError(f"DIFFKFC_TRAIN_ATTENTION must be one of {TRAIN_ATTENTIONS}, got {kind!r}")
    return kind


def bf16_residual() -> bool:
    """Whether the pre-norm decoder's residual stream is kept in autocast's 16-bit dtype while
    training (``DIFFKFC_BF16_RESIDUAL=1``; ``0``, the default, keeps it in float32).

    Under autocast the projections return bf16 but the tokens, and so every residual sum,
    are float32: each LayerNorm reads float32 rows, each add writes them, and their gradients
    flow back in float32, the bulk of the bytes of the step's fused LayerNorm / dropout / add
    kernels. In bf16 (as Megatron-LM trains without ``fp32_residual_connection``) those
    bytes halve; the LayerNorms still compute in float32 (autocast upcasts their input), the
    weights and Adam stay float32. Sampling, evaluation and float32 training are unchanged."""
    return env_switch("DIFFKFC_BF16_RESIDUAL")


def split_projections() -> bool:
    """Whether the decoder's attention computes q, k and v (and the cross-attention's k and v)
    while training as one GEMM each on row blocks of the packed ``qkv`` / ``kv`` weight
    (``DIFFKFC_SPLIT_QKV``: ``1``, or ``0`` for the one packed GEMM).

    With the packed GEMM, autograd gathers the attention's dq, dk and dv into the packed
    gradient: a copy of three activations a layer (the ``stack`` kernels of a training profile).
    Split, each GEMM's backward reads its gradient as the attention returns it. The same sums;
    the parameters and checkpoints are the same. Sampling keeps the packed GEMM."""
    return env_switch("DIFFKFC_SPLIT_QKV")


def _split_linear(layer: nn.Linear, x: torch.Tensor, parts: int) -> tuple[torch.Tensor, ...]:
    """``layer(x).chunk(parts, -1)`` as ``parts`` GEMMs on row blocks of ``layer``'s weight
    (:func:`split_projections`); under autocast the weight and ``x`` are cast once, not per block."""
    w, b = layer.weight, layer.bias
    dtype = _attention_dtype(x)
    if w.dtype != dtype:
        w, b = w.to(dtype), None if b is None else b.to(dtype)
    x = x.to(dtype)
    bs = (None,) * parts if b is None else b.chunk(parts)
    return tuple(F.linear(x, wi, bi) for wi, bi in zip(w.chunk(parts), bs))


def _triton_attention(q, k, v, attn_mask, dropout_p):
    """The decoder's attention on :mod:`diffkfc.triton.attention`: ``attn_mask`` is what
    :func:`sdpa_key_mask` built (``[B, 1, 1, S]`` bool or 0 / -inf bias, or ``None``)."""
    from ..triton.attention import key_masked_attention

    valid = None
    if attn_mask is not None:
        valid = attn_mask[:, 0, 0, :]
        if valid.dtype != torch.bool:
            valid = valid == 0
    return key_masked_attention(q, k, v, valid, dropout_p=dropout_p)


def _sdpa(q, k, v, attn_mask, dropout_p):
    # the pure-PyTorch path (a forced ``reference`` backend) keeps SDPA
    if dropout_p > 0.0 and q.is_cuda and train_attention() == "triton" and _forced_backend() != "reference":
        from ..triton.attention import MAX_DROPOUT_HEAD_DIM

        if q.shape[-1] <= MAX_DROPOUT_HEAD_DIM:  # wider heads keep SDPA
            return _triton_attention(q, k, v, attn_mask, dropout_p)
    names = sdpa_backends()
    if names is None:
        return F.scaled_dot_product_attention(q, k, v, attn_mask=attn_mask, dropout_p=dropout_p)
    from torch.nn.attention import SDPBackend, sdpa_kernel

    kinds = {"flash": SDPBackend.FLASH_ATTENTION, "efficient": SDPBackend.EFFICIENT_ATTENTION,
             "cudnn": SDPBackend.CUDNN_ATTENTION, "math": SDPBackend.MATH}
    with sdpa_kernel([kinds[n] for n in names]):
        return F.scaled_dot_product_attention(q, k, v, attn_mask=attn_mask, dropout_p=dropout_p)


class _Attention(nn.Module):
    """Multi-head attention on ``F.scaled_dot_product_attention`` with an SDPA-ready mask
    (:func:`sdpa_key_mask`, ``None`` = attend every key)."""

    def __init__(self, *, d_model: int, num_heads: int, dropout: float, cross: bool) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.dropout = dropout
        self.cross = cross
        if cross:
            self.q = nn.Linear(d_model, d_model)
            self.kv = nn.Linear(d_model, 2 * d_model)
        else:
            self.qkv = nn.Linear(d_model, 3 * d_model)
        self.out = nn.Linear(d_model, d_model)

    def project_kv(self, memory: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Cross-attention keys and values of ``memory`` ``[B, S, d]``: each ``[B, H, S, Dh]``.
        The memory does not depend on the diffusion step, so a sampler computes this once."""
        b, s, d = memory.shape
        h = self.num_heads
        if self.training and split_projections():
            k, v = (t.view(b, s, h, d // h).transpose(1, 2) for t in _split_linear(self.kv, memory, 2))
            return k, v
        k, v = self.kv(memory).view(b, s, 2, h, d // h).permute(2, 0, 3, 1, 4).unbind(0)
        return k, v

    def forward(self, x: torch.Tensor, attn_mask: torch.Tensor | None, memory: torch.Tensor | None = None,
                kv: tuple[torch.Tensor, torch.Tensor] | None = None) -> torch.Tensor:
        b, n, d = x.shape
        h = self.num_heads
        if self.cross:
            q = self.q(x).view(b, n, h, d // h).transpose(1, 2)
            if kv is None:
                assert memory is not None
                kv = self.project_kv(memory)
            k, v = kv
            if k.dtype != q.dtype:  # K/V cached outside the autocast region of this call
                k, v = k.to(q.dtype), v.to(q.dtype)
        elif self.training and split_projections():
            q, k, v = (t.view(b, n, h, d // h).transpose(1, 2) for t in _split_linear(self.qkv, x, 3))
        else:
            q, k, v = self.qkv(x).view(b, n, 3, h, d // h).permute(2, 0, 3, 1, 4).unbind(0)
        if attn_mask is not None and attn_mask.dtype != torch.bool and attn_mask.dtype != q.dtype:
            attn_mask = attn_mask.to(q.dtype)  # a float mask built for another dtype (SDPA takes q's only)
        out = _sdpa(q, k, v, attn_mask, self.dropout if self.training else 0.0)
        return self.out(out.transpose(1, 2).reshape(b, n, d))


class DecoderLayer(nn.Module):
    """Self-attention over ``[t, text, frames]``, cross-attention to the encoder memory, FFN.

    Pre-norm (``norm_first=True``: ``x + f(LN(x))``) or post-norm as MDM
    (``LN(x + f(x))``); dropout after each sub-layer.
    """

    def __init__(self, *, d_model: int, num_heads: int, ffn_dim: int, dropout: float, activation: str,
                 norm_first: bool) -> None:
        super().__init__()
        self.norm_first = norm_first
        self.self_attn = _Attention(d_model=d_model, num_heads=num_heads, dropout=dropout, cross=False)
        self.cross_attn = _Attention(d_model=d_model, num_heads=num_heads, dropout=dropout, cross=True)
        self.ffn = SeededSequential(
            nn.Linear(d_model, ffn_dim), _activation(activation), SeededDropout(dropout), nn.Linear(ffn_dim, d_model)
        )
        self.norm1, self.norm2, self.norm3 = nn.LayerNorm(d_model), nn.LayerNorm(d_model), nn.LayerNorm(d_model)
        self.drop1, self.drop2, self.drop3 = SeededDropout(dropout), SeededDropout(dropout), SeededDropout(dropout)

    def forward(self, x: torch.Tensor, self_mask: torch.Tensor | None, memory: torch.Tensor | None,
                cross_mask: torch.Tensor | None, kv: tuple[torch.Tensor, torch.Tensor] | None = None,
                seeds: torch.Tensor | None = None) -> torch.Tensor:
        """``self_mask`` / ``cross_mask``: SDPA-ready masks (:func:`sdpa_key_mask`) or ``None``;
        ``kv``: this layer's cached cross-attention K/V of ``memory`` (then ``memory`` may be ``None``);
        ``seeds``: the step's hash-dropout seeds (:mod:`diffkfc.model.dropout`), or ``None``."""
        s = seeds
        if self.norm_first:
            x = x + self.drop1(self.self_attn(self.norm1(x), self_mask), s)
            x = x + self.drop2(self.cross_attn(self.norm2(x), cross_mask, memory, kv), s)
            x = x + self.drop3(self.ffn(self.norm3(x), s), s)
        else:
            x = self.norm1(x + self.drop1(self.self_attn(x, self_mask), s))
            x = self.norm2(x + self.drop2(self.cross_attn(x, cross_mask, memory, kv), s))
            x = self.norm3(x + self.drop3(self.ffn(x, s), s))
        return x


class Decoder(nn.Module):
    """Stack of :class:`DecoderLayer` (final LayerNorm when pre-norm)."""

    def __init__(self, *, d_model: int, num_heads: int, ffn_dim: int, num_layers: int, dropout: float,
                 activation: str, norm_first: bool) -> None:
        super().__init__()
        self.layers = nn.ModuleList(
            DecoderLayer(d_model=d_model, num_heads=num_heads, ffn_dim=ffn_dim, dropout=dropout,
                         activation=activation, norm_first=norm_first)
            for _ in range(num_layers)
        )
        self.norm = nn.LayerNorm(d_model) if norm_first else nn.Identity()

    def project_memory(self, memory: torch.Tensor) -> tuple[tuple[torch.Tensor, torch.Tensor], ...]:
        """Every layer's cross-attention K/V of ``memory`` (computed once per sample)."""
        return tuple(layer.cross_attn.project_kv(memory) for layer in self.layers)

    def forward(self, x: torch.Tensor, key_mask: torch.Tensor | None, memory: torch.Tensor | None,
                memory_mask: torch.Tensor | None,
                kv: tuple[tuple[torch.Tensor, torch.Tensor], ...] | None = None,
                seeds: torch.Tensor | None = None) -> torch.Tensor:
        """``key_mask`` ``[B, S]`` / ``memory_mask`` ``[B, M]`` bool (True = attend), ``None`` =
        no padding (SDPA without a mask: the Flash path); ``kv``: :meth:`project_memory`;
        ``seeds``: the step's hash-dropout seeds (:mod:`diffkfc.model.dropout`), or ``None``."""
        dtype = _attention_dtype(x)
        self_mask, cross_mask = sdpa_key_mask(key_mask, dtype), sdpa_key_mask(memory_mask, dtype)
        if self.training and dtype != x.dtype and self.layers and all(layer.norm_first for layer in self.layers) \
                and bf16_residual():
            x = x.to(dtype)  # the residual stream in autocast's dtype (bf16_residual)
        if self.layers and all(layer.norm_first for layer in self.layers) and fused_norm_enabled(x, self.training):
            return self._forward_fused(x, self_mask, memory, cross_mask, kv)
        for i, layer in enumerate(self.layers):
            x = layer(x, self_mask, memory, cross_mask, None if kv is None else kv[i], seeds)
        return self.norm(x)

    def _forward_fused(self, x, self_mask, memory, cross_mask, kv) -> torch.Tensor:
        """The pre-norm stack with every residual add fused with the LayerNorm after it
        (the next sub-layer's, the next layer's first, or the final one): 25 kernels for 8
        layers where eager runs 25 LayerNorms and 24 adds. Same sums, same rounding of the
        residual stream; inference only (:func:`fused_norm_enabled`)."""
        from diffkfc.triton.norm import add_layer_norm

        def step(res, out, norm):
            return add_layer_norm(res, out.to(res.dtype), norm)  # autocast: bf16 outputs, fp32 stream

        x, h = add_layer_norm(x, None, self.layers[0].norm1)
        last = len(self.layers) - 1
        for i, layer in enumerate(self.layers):
            x, h = step(x, layer.self_attn(h, self_mask), layer.norm2)
            x, h = step(x, layer.cross_attn(h, cross_mask, memory, None if kv is None else kv[i]), layer.norm3)
            x, h = step(x, layer.ffn(h), self.layers[i + 1].norm1 if i < last else self.norm)
        return h
