"""Model configuration: a frozen, keyword-only dataclass and the named presets.

Presets (parameter counts measured with ``feature_dim=263`` and the preset's text
encoder dimension; the frozen text encoder itself is not part of the model):

==========  =====  =====  =====  ==========  ===========================  ==========
preset      d      heads  FFN    enc + dec   windows                      parameters
==========  =====  =====  =====  ==========  ===========================  ==========
``paper``   512    8      1024   8 + 8       2, 2, 4, 4, 6, 6, 8, global  45,404,935
``small``   256    4      512    4 + 4       2, 4, 8, global               6,031,879
``tiny``    32     2      64     2 + 2       2, global                        82,983
==========  =====  =====  =====  ==========  ===========================  ==========

``paper`` follows the paper's implementation details (decoder: 8 layers, 8 heads,
d 512, FFN 1024; encoder: 8 DMA blocks with dilation windows {2,2,4,4,6,6,8,N}). Its
text encoder defaults to MiniLM (384-d, SPEC §3); pass ``text_encoder="clip"`` for the
paper's CLIP ViT-B/32 (512-d) — :func:`model_config` then sets ``text_dim`` to match.
``small`` suits the embedded ~20-clip data set; ``tiny`` is for tests.

A global window is written ``-1`` (:data:`GLOBAL_WINDOW`); it means ``N - 1`` for a
sequence of ``N`` frames.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

__all__ = ["ModelConfig", "PRESETS", "model_config", "GLOBAL_WINDOW", "TEXT_DIMS"]

GLOBAL_WINDOW = -1

#: Output size of each text encoder (see :mod:`diffkfc.model.text`).
TEXT_DIMS = {"minilm": 384, "clip": 512, "hash": 64}


@dataclass(frozen=True, kw_only=True)
class ModelConfig:
    """Architecture of a :class:`~diffkfc.model.DiffKFC` network.

    Attributes:
        feature_dim: size ``D`` of one pose feature vector (263 HumanML3D, 251 KIT, the
            skeleton's ``feature_size`` for DeepMimic).
        d_model: token width ``d``.
        num_heads: attention heads (encoder DMA and decoder).
        ffn_dim: hidden width of the decoder FFN and of the encoder block MLP.
        encoder_layers: DMA blocks of the keyframe encoder.
        decoder_layers: transformer layers of the decoder.
        windows: one dilation window per encoder block (``-1`` = global).
        text_encoder: name of the frozen text encoder the model is trained with
            (``"minilm"``, ``"clip"``, ``"hash"``); recorded for checkpoints.
        text_dim: size ``E`` of the text embeddings fed to the model.
        dropout: dropout in the decoder and the encoder MLPs.
        activation: ``"gelu"`` or ``"relu"``.
        norm_first: pre-norm decoder layers (``True``, with a final LayerNorm) or
            post-norm as in MDM / ``nn.TransformerDecoderLayer`` (``False``).
        placement: keyframe tokens carry the placement channels (root x, z, height,
            heading sin, cos, and a placed flag: 6 more inputs, SPEC §3 "placed
            keyframes"). A config without this key (a checkpoint from before placed
            keyframes) reads as ``False``, so such checkpoints still load.
    """

    feature_dim: int = 263
    d_model: int = 512
    num_heads: int = 8
    ffn_dim: int = 1024
    encoder_layers: int = 8
    decoder_layers: int = 8
    windows: tuple[int, ...] = (2, 2, 4, 4, 6, 6, 8, GLOBAL_WINDOW)
    text_encoder: str = "minilm"
    text_dim: int = 384
    dropout: float = 0.1
    activation: str = "gelu"
    norm_first: bool = True
    placement: bool = True

    def __post_init__(self) -> None:
        object.__setattr__(self, "windows", tuple(int(w) for w in self.windows))
        for name in ("feature_dim", "d_model", "num_heads", "ffn_dim", "text_dim"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"ModelConfig.{name} must be a positive int, got {value!r}")
        for name in ("encoder_layers", "decoder_layers"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise ValueError(f"ModelConfig.{name} must be an int >= 0, got {value!r}")
        if self.d_model % self.num_heads:
            raise ValueError(f"ModelConfig.d_model ({self.d_model}) must be divisible by num_heads ({self.num_heads})")
        if len(self.windows) != self.encoder_layers:
            raise ValueError(
                f"ModelConfig.windows must have one entry per encoder layer ({self.encoder_layers}), "
                f"got {len(self.windows)}: {self.windows}"
            )
        if any(w < GLOBAL_WINDOW for w in self.windows):
            raise ValueError(f"ModelConfig.windows entries must be >= 0 or -1 (global), got {self.windows}")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"ModelConfig.dropout must lie in [0, 1), got {self.dropout}")
        if self.activation not in ("gelu", "relu"):
            raise ValueError(f"ModelConfig.activation must be 'gelu' or 'relu', got {self.activation!r}")

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (tuples become lists)."""
        out = dataclasses.asdict(self)
        out["windows"] = list(self.windows)
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "ModelConfig":
        """Inverse of :meth:`to_dict`; unknown keys are a ``ValueError``. A config without
        ``placement`` predates placed keyframes and reads as ``placement=False``."""
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"ModelConfig.from_dict: unknown keys {unknown}; known: {sorted(known)}")
        data = {"placement": False, **data}
        return cls(**data)

    def replace(self, **changes: Any) -> "ModelConfig":
        return dataclasses.replace(self, **changes)


PRESETS: dict[str, ModelConfig] = {
    "paper": ModelConfig(),
    "small": ModelConfig(
        d_model=256, num_heads=4, ffn_dim=512, encoder_layers=4, decoder_layers=4, windows=(2, 4, 8, GLOBAL_WINDOW)
    ),
    "tiny": ModelConfig(
        d_model=32,
        num_heads=2,
        ffn_dim=64,
        encoder_layers=2,
        decoder_layers=2,
        windows=(2, GLOBAL_WINDOW),
        text_encoder="hash",
        text_dim=TEXT_DIMS["hash"],
        dropout=0.0,
    ),
}


def model_config(preset: str = "paper", **overrides: Any) -> ModelConfig:
    """The preset ``preset`` with ``overrides`` applied.

    Overriding ``text_encoder`` without ``text_dim`` sets ``text_dim`` to that encoder's
    size (:data:`TEXT_DIMS`); overriding ``encoder_layers`` without ``windows`` is an
    error unless the count matches.
    """
    if preset not in PRESETS:
        raise ValueError(f"model_config: preset must be one of {sorted(PRESETS)}, got {preset!r}")
    if "text_encoder" in overrides and "text_dim" not in overrides:
        name = overrides["text_encoder"]
        if name not in TEXT_DIMS:
            raise ValueError(f"model_config: text_encoder must be one of {sorted(TEXT_DIMS)}, got {name!r}")
        overrides["text_dim"] = TEXT_DIMS[name]
    return dataclasses.replace(PRESETS[preset], **overrides)
