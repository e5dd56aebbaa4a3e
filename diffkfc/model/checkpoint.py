"""Checkpoints: a directory of safetensors weights and JSON, never a pickle.

Layout of a checkpoint directory (written atomically: into a temporary sibling
directory that is renamed onto the target when complete)::

    config.json              {"format", "version", "step", "model": ModelConfig.to_dict(),
                              + the caller's extra_config: mean, std, skeleton,
                              text_encoder, feature_dim, train, ...}
    model.safetensors        the network's state_dict (the raw, optimised weights)
    ema.safetensors          EMA weights, same keys            (optional)
    optimizer.safetensors    optimizer tensors                 (optional, for resume)
    optimizer.json           optimizer structure + hyper-parameters, tensors referenced
    train_state.safetensors  RNG states and other tensors      (optional, for resume)
    train_state.json         step, data sampler position, python/numpy RNG, ...

Nested state (an optimizer ``state_dict``, RNG states) is stored as a JSON tree in
which every tensor is replaced by ``{"__tensor__": key}`` and saved under ``key`` in the
matching ``.safetensors`` file; tuples and dicts with non-string keys are tagged so the
tree reads back exactly (:func:`save_tree` / :func:`load_tree`).

Loading reads only JSON and safetensors (no ``torch.load``, no unpickling). Anything
missing, truncated or mismatched — a missing file, a corrupt safetensors header, a
tensor whose name or shape does not match the model built from ``config.json``, an
unknown model-config key — raises ``ValueError`` naming the file.
"""
from __future__ import annotations

import json
import math
import os
import re
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import torch
from safetensors.torch import load_file, save_file

__all__ = [
    "CONFIG_FILE",
    "MODEL_FILE",
    "EMA_FILE",
    "FORMAT",
    "VERSION",
    "LoadedCheckpoint",
    "save_checkpoint",
    "load_checkpoint",
    "read_config",
    "load_weights",
    "load_optimizer_state",
    "load_train_state",
    "save_tree",
    "load_tree",
    "is_checkpoint",
    "resolve_checkpoint",
    "CHECKPOINTS",
    "STEP_DIR",
]

FORMAT = "diffkfc-checkpoint"
VERSION = 1
CONFIG_FILE = "config.json"
MODEL_FILE = "model.safetensors"
EMA_FILE = "ema.safetensors"
OPTIMIZER_STEM = "optimizer"
TRAIN_STATE_STEM = "train_state"

_TENSOR, _TUPLE, _ITEMS, _FLOAT = "__tensor__", "__tuple__", "__items__", "__float__"


# --------------------------------------------------------------------------- trees
def _encode(obj: Any, tensors: dict[str, torch.Tensor], path: str) -> Any:
    if isinstance(obj, torch.Tensor):
        key = path or "root"
        tensors[key] = obj.detach().to("cpu", copy=True).contiguous()
        return {_TENSOR: key}
    if isinstance(obj, bool) or obj is None or isinstance(obj, (int, str)):
        return obj
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else {_FLOAT: repr(obj)}
    if isinstance(obj, tuple):
        return {_TUPLE: [_encode(v, tensors, f"{path}.{i}") for i, v in enumerate(obj)]}
    if isinstance(obj, list):
        return [_encode(v, tensors, f"{path}.{i}") for i, v in enumerate(obj)]
    if isinstance(obj, Mapping):
        if all(isinstance(k, str) and not k.startswith("__") for k in obj):
            return {k: _encode(v, tensors, f"{path}.{k}" if path else k) for k, v in obj.items()}
        items = []
        for k, v in obj.items():
            if not isinstance(k, (str, int)) or isinstance(k, bool):
                raise TypeError(f"save_tree: dict keys must be str or int, got {type(k).__name__} at {path!r}")
            items.append([k, _encode(v, tensors, f"{path}.{k}" if path else str(k))])
        return {_ITEMS: items}
    if hasattr(obj, "item") and hasattr(obj, "dtype"):  # numpy scalar
        return _encode(obj.item(), tensors, path)
    raise TypeError(f"save_tree: cannot store {type(obj).__name__} at {path!r} (tensors, JSON values, tuples only)")


def _decode(obj: Any, tensors: Mapping[str, torch.Tensor], where: Path) -> Any:
    if isinstance(obj, list):
        return [_decode(v, tensors, where) for v in obj]
    if not isinstance(obj, dict):
        return obj
    if _TENSOR in obj:
        key = obj[_TENSOR]
        if key not in tensors:
            raise ValueError(f"{where}: refers to tensor {key!r}, which is missing from its .safetensors file")
        return tensors[key]
    if _TUPLE in obj:
        return tuple(_decode(v, tensors, where) for v in obj[_TUPLE])
    if _ITEMS in obj:
        return {k: _decode(v, tensors, where) for k, v in obj[_ITEMS]}
    if _FLOAT in obj:
        return float(obj[_FLOAT])
    return {k: _decode(v, tensors, where) for k, v in obj.items()}


def save_tree(directory: str | os.PathLike, stem: str, tree: Any) -> None:
    """Write ``tree`` as ``<stem>.json`` + ``<stem>.safetensors`` in ``directory``."""
    directory = Path(directory)
    tensors: dict[str, torch.Tensor] = {}
    encoded = _encode(tree, tensors, "")
    save_file(tensors, str(directory / f"{stem}.safetensors"))
    (directory / f"{stem}.json").write_text(json.dumps(encoded) + "\n", encoding="utf-8")


def load_tree(directory: str | os.PathLike, stem: str) -> Any:
    """Inverse of :func:`save_tree`; ``ValueError`` naming the file if anything is wrong."""
    directory = Path(directory)
    structure = _read_json(directory / f"{stem}.json")
    tensors = _read_safetensors(directory / f"{stem}.safetensors")
    return _decode(structure, tensors, directory / f"{stem}.json")


# --------------------------------------------------------------------------- readers
def _read_json(path: Path) -> Any:
    if not path.is_file():
        raise ValueError(f"checkpoint file missing: {path}")
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"corrupt checkpoint file {path}: not valid JSON ({exc})") from exc


def _read_safetensors(path: Path) -> dict[str, torch.Tensor]:
    if not path.is_file():
        raise ValueError(f"checkpoint file missing: {path}")
    try:
        return load_file(str(path), device="cpu")
    except Exception as exc:  # safetensors raises SafetensorError / OSError / others on corrupt data
        raise ValueError(f"corrupt checkpoint file {path}: cannot read safetensors ({exc})") from exc


def is_checkpoint(path: str | os.PathLike) -> bool:
    """Whether ``path`` is a directory holding a ``config.json`` and weights.

    The weights are ``model.safetensors`` and/or ``ema.safetensors`` (an inference-only
    checkpoint, like the shipped model, holds only the EMA weights).
    """
    path = Path(path)
    return (path / CONFIG_FILE).is_file() and ((path / MODEL_FILE).is_file() or (path / EMA_FILE).is_file())


CHECKPOINTS = "checkpoints"
STEP_DIR = re.compile(r"^step-(\d+)$")


def resolve_checkpoint(path: str | os.PathLike, *, what: str = "checkpoint") -> Path:
    """The checkpoint directory ``path`` names: ``path`` itself when it is a checkpoint,
    else the newest ``checkpoints/step-*`` (or ``step-*``) checkpoint in it (a training
    run directory). ``what`` names the argument in the error, which lists what was looked for.
    """
    path = Path(path)
    if is_checkpoint(path):
        return path
    found, looked = [], [f"{path}/{CONFIG_FILE} with {MODEL_FILE} or {EMA_FILE}"]
    for root in (path / CHECKPOINTS, path):
        looked.append(f"{root}/step-*/")
        if root.is_dir():
            for d in root.iterdir():
                m = STEP_DIR.match(d.name)
                if m and is_checkpoint(d):
                    found.append((int(m.group(1)), d))
    if not found:
        state = "does not exist" if not path.exists() else "is not a checkpoint or training run directory"
        raise FileNotFoundError(f"{what} {path} {state}; looked for: " + "; ".join(looked))
    return max(found)[1]


def read_config(directory: str | os.PathLike) -> dict[str, Any]:
    """The checkpoint's ``config.json`` after format checks."""
    directory = Path(directory)
    if not directory.is_dir():
        raise ValueError(f"checkpoint directory not found: {directory}")
    path = directory / CONFIG_FILE
    config = _read_json(path)
    if not isinstance(config, dict):
        raise ValueError(f"corrupt checkpoint file {path}: expected a JSON object, got {type(config).__name__}")
    if config.get("format") != FORMAT:
        raise ValueError(f"{path}: not a diffkfc checkpoint (format {config.get('format')!r}, expected {FORMAT!r})")
    if not isinstance(config.get("version"), int) or config["version"] > VERSION:
        raise ValueError(
            f"{path}: checkpoint version {config.get('version')!r} is not supported (this diffkfc reads <= {VERSION})"
        )
    for key in ("model", "step"):
        if key not in config:
            raise ValueError(f"{path}: missing required key {key!r}")
    if not isinstance(config["model"], dict):
        raise ValueError(f"{path}: 'model' must be a JSON object (a ModelConfig), got {type(config['model']).__name__}")
    return config


def load_weights(path: str | os.PathLike, reference: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Read a safetensors state dict and check it against ``reference`` (names, shapes).

    Returns the tensors cast to each reference tensor's dtype (still on the CPU).
    """
    path = Path(path)
    tensors = _read_safetensors(path)
    missing = [k for k in reference if k not in tensors]
    unexpected = [k for k in tensors if k not in reference]
    if missing or unexpected:
        raise ValueError(
            f"checkpoint file {path} does not match the model: missing {_few(missing)}, unexpected {_few(unexpected)}"
        )
    out = {}
    for name, ref in reference.items():
        t = tensors[name]
        if tuple(t.shape) != tuple(ref.shape):
            raise ValueError(
                f"checkpoint file {path}: tensor {name!r} has shape {tuple(t.shape)}, the model expects {tuple(ref.shape)}"
            )
        out[name] = t.to(ref.dtype)
    return out


def _few(keys: list[str], n: int = 5) -> str:
    if not keys:
        return "none"
    more = f" (+{len(keys) - n} more)" if len(keys) > n else ""
    return ", ".join(repr(k) for k in keys[:n]) + more


def load_optimizer_state(directory: str | os.PathLike) -> dict[str, Any]:
    """The optimizer ``state_dict`` saved with the checkpoint (for exact resume)."""
    state = load_tree(directory, OPTIMIZER_STEM)
    if not isinstance(state, dict) or "state" not in state or "param_groups" not in state:
        raise ValueError(f"corrupt checkpoint file {Path(directory) / (OPTIMIZER_STEM + '.json')}: not an optimizer state")
    return state


def load_train_state(directory: str | os.PathLike) -> dict[str, Any]:
    """The trainer state (RNG states, data position, ...) saved with the checkpoint."""
    state = load_tree(directory, TRAIN_STATE_STEM)
    if not isinstance(state, dict):
        raise ValueError(f"corrupt checkpoint file {Path(directory) / (TRAIN_STATE_STEM + '.json')}: expected an object")
    return state


# --------------------------------------------------------------------------- save
def _state_dict(obj: torch.nn.Module | Mapping[str, torch.Tensor]) -> Mapping[str, torch.Tensor]:
    if isinstance(obj, torch.nn.Module):
        return _unwrap(obj).state_dict()
    if hasattr(obj, "state_dict") and not isinstance(obj, Mapping):
        return obj.state_dict()
    return obj


def _unwrap(model: torch.nn.Module) -> torch.nn.Module:
    return getattr(model, "module", model)  # DistributedDataParallel / compiled wrappers


def _cpu_copy(state: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    return {k: v.detach().to("cpu", copy=True).contiguous() for k, v in state.items()}


def save_checkpoint(
    directory: str | os.PathLike,
    model: torch.nn.Module,
    *,
    ema: torch.nn.Module | Mapping[str, torch.Tensor] | Any | None = None,
    optimizer: torch.optim.Optimizer | None = None,
    extra_config: Mapping[str, Any] | None = None,
    step: int,
    rng: Mapping[str, Any] | None = None,
) -> Path:
    """Write a checkpoint directory atomically and return its path.

    Args:
        directory: the checkpoint directory (replaced if it exists).
        model: the network (a ``DiffKFC`` or a wrapper with ``.module``); its
            ``config.to_dict()`` is stored as ``config["model"]``.
        ema: EMA weights — a module, a state dict, or an object with ``state_dict()``.
        optimizer: saved as ``optimizer.safetensors`` + ``optimizer.json``.
        extra_config: JSON values merged into ``config.json`` (mean, std, skeleton,
            text_encoder, feature_dim, train, ...).
        step: the training step the weights belong to.
        rng: trainer state (tensors and JSON values) saved as ``train_state.*``.
    """
    directory = Path(directory)
    net = _unwrap(model)
    config: dict[str, Any] = {"format": FORMAT, "version": VERSION, "step": int(step)}
    model_cfg = getattr(net, "config", None)
    if model_cfg is None or not hasattr(model_cfg, "to_dict"):
        raise TypeError("save_checkpoint: model must have a .config with to_dict() (a DiffKFC)")
    config["model"] = model_cfg.to_dict()
    for key, value in (extra_config or {}).items():
        if key in ("format", "version", "step", "model"):
            raise ValueError(f"save_checkpoint: extra_config may not set {key!r}")
        config[key] = value
    text = json.dumps(config, indent=2) + "\n"  # fail before touching the disk

    directory.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=directory.parent, prefix=f".{directory.name}.tmp-"))
    try:
        save_file(_cpu_copy(net.state_dict()), str(tmp / MODEL_FILE))
        if ema is not None:
            save_file(_cpu_copy(_state_dict(ema)), str(tmp / EMA_FILE))
        if optimizer is not None:
            save_tree(tmp, OPTIMIZER_STEM, optimizer.state_dict())
        if rng is not None:
            save_tree(tmp, TRAIN_STATE_STEM, dict(rng))
        (tmp / CONFIG_FILE).write_text(text, encoding="utf-8")
        for f in tmp.iterdir():
            with open(f, "rb") as fh:
                os.fsync(fh.fileno())
        os.chmod(tmp, 0o777 & ~_umask())
        old = None
        if directory.exists():
            old = Path(tempfile.mkdtemp(dir=directory.parent, prefix=f".{directory.name}.old-"))
            os.replace(directory, old / directory.name)
        os.replace(tmp, directory)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return directory


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


# --------------------------------------------------------------------------- load
@dataclass(frozen=True)
class LoadedCheckpoint:
    """What :func:`load_checkpoint` returns.

    Attributes:
        model: the ``DiffKFC`` network on the requested device, in ``eval()`` mode.
        config: the whole ``config.json`` (``model``, ``mean``, ``std``, ``skeleton``,
            ``text_encoder``, ``feature_dim``, ``step``, ``train``, ...).
        path: the checkpoint directory.
        weights: ``"ema"`` or ``"model"`` — which weights were loaded.
    """

    model: torch.nn.Module
    config: dict[str, Any]
    path: Path
    weights: str = "model"


def load_checkpoint(
    directory: str | os.PathLike, *, device: str | torch.device = "cpu", use_ema: bool = True
) -> LoadedCheckpoint:
    """Build the ``DiffKFC`` described by ``config.json`` and load its weights.

    ``use_ema=True`` loads ``ema.safetensors`` when the checkpoint has one (the weights
    to sample with) and ``model.safetensors`` otherwise (an inference-only checkpoint,
    EMA weights alone, loads with ``use_ema=True``).
    """
    from .config import ModelConfig
    from .diffkfc import DiffKFC

    directory = Path(directory)
    config = read_config(directory)
    try:
        model_cfg = ModelConfig.from_dict(dict(config["model"]))
    except (ValueError, TypeError) as exc:
        raise ValueError(f"{directory / CONFIG_FILE}: invalid model config: {exc}") from exc
    model = DiffKFC(model_cfg)
    use = "ema" if use_ema and (directory / EMA_FILE).is_file() else "model"
    path = directory / (EMA_FILE if use == "ema" else MODEL_FILE)
    state = load_weights(path, model.state_dict())
    model.load_state_dict(state, strict=True)
    model.to(device).eval()
    return LoadedCheckpoint(model=model, config=config, path=directory, weights=use)
