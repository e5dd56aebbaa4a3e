"""The official T2M text–motion evaluator (Guo et al. 2022), loaded from the files users
download for the HumanML3D / KIT-ML benchmark, so that FID / R-Precision / MM-Dist /
Diversity are comparable with published tables.

Files (``DIR`` is the folder holding them; ``diffkfc eval --evaluator t2m:DIR``)::

    DIR/<t2m|kit>/text_mot_match/model/finest.tar   # movement_encoder, text_encoder, motion_encoder
    DIR/<t2m|kit>/Comp_v6_KLD01/meta/mean.npy, std.npy   # the evaluator's feature normalisation
    DIR/glove/our_vab_data.npy, our_vab_words.pkl, our_vab_idx.pkl   # GloVe vectors + vocabulary

``finest.tar`` is read with ``torch.load(weights_only=True)``; the two vocabulary pickles
(a list of words, a word -> index dict) with an unpickler that accepts plain Python data
only (no classes or functions).

Networks, from the published architecture (same parameter names and shapes, so the
official state dicts load): a movement encoder (two stride-2 ``Conv1d(k=4)`` + LeakyReLU
and a linear layer over the features without the 4 foot contacts), a motion encoder
(linear -> bidirectional GRU over ``length // 4`` steps -> MLP with LayerNorm) and a
text encoder (GloVe word vector + linear embedding of a 15-way POS one-hot -> linear ->
bidirectional GRU -> MLP). Both GRUs start from a learned hidden state. Text tokens are
HumanML3D's ``word/POS``: ``sos/OTHER``, at most 20 tokens, ``eos/OTHER``; words outside
the vocabulary become ``unk/OTHER``; words in the official lists of location, body-part,
object, action and manner words get those POS classes.
"""
from __future__ import annotations

import pickle
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
import torch.nn as nn
from torch.nn.utils.rnn import pack_padded_sequence

__all__ = ["T2MEvaluator", "load_t2m_evaluator", "t2m_files", "POS_CLASSES", "MovementEncoder", "MotionEncoder",
           "TextEncoder", "T2M_DIMS"]

POS_CLASSES = ("VERB", "NOUN", "DET", "ADP", "NUM", "AUX", "PRON", "ADJ", "ADV", "Loc_VIP", "Body_VIP",
               "Obj_VIP", "Act_VIP", "Desc_VIP", "OTHER")
_VIP = {
    "Loc_VIP": ("left", "right", "clockwise", "counterclockwise", "anticlockwise", "forward", "back", "backward",
                "up", "down", "straight", "curve"),
    "Body_VIP": ("arm", "chin", "foot", "feet", "face", "hand", "mouth", "leg", "waist", "eye", "knee", "shoulder",
                 "thigh"),
    "Obj_VIP": ("stair", "dumbbell", "chair", "window", "floor", "car", "ball", "handrail", "baseball",
                "basketball"),
    "Act_VIP": ("walk", "run", "swing", "pick", "bring", "kick", "put", "squat", "throw", "hop", "dance", "jump",
                "turn", "stumble", "stop", "sit", "lift", "lower", "raise", "wash", "stand", "kneel", "stroll",
                "rub", "bend", "balance", "flap", "jog", "shuffle", "lean", "rotate", "spin", "spread", "climb"),
    "Desc_VIP": ("slowly", "carefully", "fast", "careful", "slow", "quickly", "happy", "angry", "sad", "happily",
                 "angrily", "sadly"),
}
_VIP_OF = {w: k for k, words in _VIP.items() for w in words}
MAX_TOKENS = 20
UNIT_LENGTH = 4
# feature size of each dataset (the movement encoder sees all but the 4 foot contacts)
T2M_DIMS = {"t2m": 263, "kit": 251}
WORD_DIM, HIDDEN = 300, 512


class MovementEncoder(nn.Module):
    """Local movement features: ``[B, T, D] -> [B, T // 4, 512]``."""

    def __init__(self, input_size: int, hidden_size: int = 512, output_size: int = 512):
        super().__init__()
        self.main = nn.Sequential(
            nn.Conv1d(input_size, hidden_size, 4, 2, 1), nn.Dropout(0.2), nn.LeakyReLU(0.2),
            nn.Conv1d(hidden_size, output_size, 4, 2, 1), nn.Dropout(0.2), nn.LeakyReLU(0.2))
        self.out_net = nn.Linear(output_size, output_size)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.out_net(self.main(x.transpose(1, 2)).transpose(1, 2))


class _BiGRUHead(nn.Module):
    def __init__(self, input_size: int, hidden_size: int, output_size: int):
        super().__init__()
        self.input_emb = nn.Linear(input_size, hidden_size)
        self.gru = nn.GRU(hidden_size, hidden_size, batch_first=True, bidirectional=True)
        self.output_net = nn.Sequential(nn.Linear(hidden_size * 2, hidden_size), nn.LayerNorm(hidden_size),
                                        nn.LeakyReLU(0.2), nn.Linear(hidden_size, output_size))
        self.hidden = nn.Parameter(torch.randn((2, 1, hidden_size)))

    def _run(self, x: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
        emb = self.input_emb(x)
        h0 = self.hidden.repeat(1, x.shape[0], 1)
        packed = pack_padded_sequence(emb, lengths.cpu().clamp(min=1), batch_first=True, enforce_sorted=False)
        _, last = self.gru(packed, h0)
        return self.output_net(torch.cat([last[0], last[1]], dim=-1))


class MotionEncoder(_BiGRUHead):
    """``[B, T', 512]`` movement features + lengths ``T'`` -> ``[B, 512]``."""

    def __init__(self, input_size: int = 512, hidden_size: int = 1024, output_size: int = 512):
        super().__init__(input_size, hidden_size, output_size)

    def forward(self, x: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
        return self._run(x, lengths)


class TextEncoder(_BiGRUHead):
    """Word vectors ``[B, L, 300]`` + POS one-hots ``[B, L, 15]`` + lengths -> ``[B, 512]``."""

    def __init__(self, word_size: int = WORD_DIM, pos_size: int = len(POS_CLASSES), hidden_size: int = 512,
                 output_size: int = 512):
        super().__init__(word_size, hidden_size, output_size)
        self.pos_emb = nn.Linear(pos_size, word_size)

    def forward(self, words: torch.Tensor, pos: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
        return self._run(words + self.pos_emb(pos), lengths)


class _PlainData(pickle.Unpickler):
    def find_class(self, module, name):  # lists, dicts, str and numbers need no class
        raise pickle.UnpicklingError(f"refusing to load {module}.{name}: only plain data is accepted")


def _load_plain_pickle(path: Path):
    try:
        with open(path, "rb") as fh:
            return _PlainData(fh).load()
    except (pickle.UnpicklingError, EOFError, ValueError) as e:
        raise ValueError(f"{path}: not a plain-data pickle ({e})") from None


def t2m_files(root: "str | Path", dataset: str = "t2m") -> dict[str, Path]:
    """Where each file is expected under ``root`` (``root`` may also be the dataset folder
    itself, ``root/t2m``, with ``glove/`` beside it)."""
    root = Path(root).expanduser()
    base = root / dataset if (root / dataset).is_dir() else root
    glove = root / "glove" if (root / "glove").is_dir() else base.parent / "glove"
    return {
        "checkpoint": base / "text_mot_match" / "model" / "finest.tar",
        "mean": base / "Comp_v6_KLD01" / "meta" / "mean.npy",
        "std": base / "Comp_v6_KLD01" / "meta" / "std.npy",
        "glove_vectors": glove / "our_vab_data.npy",
        "glove_words": glove / "our_vab_words.pkl",
        "glove_index": glove / "our_vab_idx.pkl",
    }


def _load_state(module: nn.Module, state, key: str, path: Path) -> None:
    if not isinstance(state, dict):
        raise ValueError(f"{path}: entry {key!r} is not a state dict")
    want = module.state_dict()
    missing = [k for k in want if k not in state]
    unexpected = [k for k in state if k not in want]
    if missing or unexpected:
        raise ValueError(f"{path}: {key!r} does not match the T2M {type(module).__name__}: missing key(s) "
                         f"{missing}, unexpected key(s) {unexpected}")
    for k, v in want.items():
        if tuple(state[k].shape) != tuple(v.shape):
            raise ValueError(f"{path}: {key}.{k} has shape {tuple(state[k].shape)}, expected {tuple(v.shape)}")
    module.load_state_dict(state)


class T2MEvaluator:
    """The official evaluator (:class:`~diffkfc.metrics.evaluator.Evaluator` protocol)."""

    def __init__(self, movement: MovementEncoder, motion: MotionEncoder, text: TextEncoder, mean: np.ndarray,
                 std: np.ndarray, vectors: np.ndarray, word_index: dict, *, device: str = "cpu"):
        self.device = torch.device(device)
        self.movement, self.motion, self.text = (m.to(self.device).eval() for m in (movement, motion, text))
        self.mean = torch.as_tensor(mean, dtype=torch.float32, device=self.device)
        self.std = torch.as_tensor(std, dtype=torch.float32, device=self.device)
        self.vectors = np.asarray(vectors, dtype=np.float32)
        self.word_index = word_index

    # ------------------------------------------------------------------ text
    def _word(self, token: str) -> tuple[np.ndarray, int]:
        word, _, pos = token.partition("/")
        i = self.word_index.get(word)
        if i is None:
            return self.vectors[self.word_index["unk"]], POS_CLASSES.index("OTHER")
        cls = _VIP_OF.get(word, pos if pos in POS_CLASSES else "OTHER")
        return self.vectors[i], POS_CLASSES.index(cls)

    @staticmethod
    def tokens_of(text: str) -> list[str]:
        """HumanML3D ``word/POS`` tokens: taken as they are when ``text`` is already tagged,
        else from diffkfc's small tagger (:func:`diffkfc.data.captions.tokenize`)."""
        parts = text.split()
        if parts and all("/" in p for p in parts):
            return parts
        from diffkfc.data.captions import tokenize

        return tokenize(text)

    @torch.inference_mode()
    def encode_text(self, texts: Sequence[str]) -> torch.Tensor:
        rows = []
        for t in texts:
            toks = ["sos/OTHER", *self.tokens_of(t)[:MAX_TOKENS], "eos/OTHER"]
            rows.append(toks + ["unk/OTHER"] * (MAX_TOKENS + 2 - len(toks)))
        lengths = torch.tensor([min(len(self.tokens_of(t)), MAX_TOKENS) + 2 for t in texts])
        words = np.zeros((len(rows), MAX_TOKENS + 2, self.vectors.shape[1]), np.float32)
        pos = np.zeros((len(rows), MAX_TOKENS + 2, len(POS_CLASSES)), np.float32)
        for b, toks in enumerate(rows):
            for k, tok in enumerate(toks):
                words[b, k], c = self._word(tok)
                pos[b, k, c] = 1.0
        return self.text(torch.from_numpy(words).to(self.device), torch.from_numpy(pos).to(self.device), lengths)

    # ------------------------------------------------------------------ motion
    @torch.inference_mode()
    def encode_motion(self, features, lengths) -> torch.Tensor:
        x = torch.as_tensor(np.asarray(features) if not torch.is_tensor(features) else features)
        x = x.to(self.device, torch.float32)
        if x.ndim != 3 or x.shape[-1] != self.mean.shape[0]:
            raise ValueError(f"features must be [B, T, {self.mean.shape[0]}] for this T2M evaluator, "
                             f"got {tuple(x.shape)}")
        x = (x - self.mean) / self.std
        n = torch.as_tensor(lengths).reshape(-1).long()
        h = self.movement(x[..., :-4])
        return self.motion(h, (n // UNIT_LENGTH).clamp(1, h.shape[1]))


def load_t2m_evaluator(root: "str | Path", *, dataset: str = "t2m", device: str = "cpu") -> T2MEvaluator:
    """Load the official evaluator from ``root`` (see the module docstring). Raises
    ``FileNotFoundError`` listing every missing file, ``ValueError`` naming a key or shape
    that does not match the published architecture."""
    if dataset not in T2M_DIMS:
        raise ValueError(f"dataset must be one of {sorted(T2M_DIMS)}, got {dataset!r}")
    files = t2m_files(root, dataset)
    missing = [f"{k}: {p}" for k, p in files.items() if not p.is_file()]
    if missing:
        raise FileNotFoundError(f"T2M evaluator in {Path(root).expanduser()}: missing file(s):\n  " +
                                "\n  ".join(missing))
    path = files["checkpoint"]
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - any unpickling failure means a bad checkpoint
        raise ValueError(f"{path}: cannot be read with torch.load(weights_only=True) ({e})") from None
    dim = T2M_DIMS[dataset]
    movement, motion, text = MovementEncoder(dim - 4), MotionEncoder(), TextEncoder()
    for key, mod in (("movement_encoder", movement), ("motion_encoder", motion), ("text_encoder", text)):
        if key not in ckpt:
            raise ValueError(f"{path}: no {key!r} entry (has {sorted(ckpt)})")
        _load_state(mod, ckpt[key], key, path)
    mean, std = np.load(files["mean"]), np.load(files["std"])
    if mean.shape != (dim,) or std.shape != (dim,):
        raise ValueError(f"{files['mean']} / std.npy: expected shape ({dim},), got {mean.shape} / {std.shape}")
    vectors = np.load(files["glove_vectors"], allow_pickle=False)
    words = _load_plain_pickle(files["glove_words"])
    index = _load_plain_pickle(files["glove_index"])
    if not isinstance(index, dict) or "unk" not in index:
        raise ValueError(f"{files['glove_index']}: expected a word -> index dict with 'unk'")
    if vectors.ndim != 2 or vectors.shape[1] != WORD_DIM or len(words) != len(vectors):
        raise ValueError(f"{files['glove_vectors']}: expected [{len(words)}, {WORD_DIM}] vectors, "
                         f"got {vectors.shape}")
    return T2MEvaluator(movement, motion, text, mean, std, vectors, index, device=device)
