"""DiffKFC model: configuration, keyframes, text encoders, keyframe encoder and decoder.

Text encoders (:mod:`diffkfc.model.text`) load lazily, so importing this package does
not import sentence-transformers or transformers.
"""
from .config import GLOBAL_WINDOW, PRESETS, TEXT_DIMS, ModelConfig, model_config
from .diffkfc import Condition, DiffKFC
from .keyframes import Keyframes
from .text import CLIPEncoder, HashEncoder, MiniLMEncoder, TextCache, TextEncoder, make_text_encoder

__all__ = [
    "ModelConfig",
    "PRESETS",
    "TEXT_DIMS",
    "GLOBAL_WINDOW",
    "model_config",
    "Keyframes",
    "DiffKFC",
    "Condition",
    "TextEncoder",
    "MiniLMEncoder",
    "CLIPEncoder",
    "HashEncoder",
    "TextCache",
    "make_text_encoder",
]
