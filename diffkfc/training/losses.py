"""Training objective: Eq. 3 on the non-keyframe entries plus MDM's kinematic losses.

One training step of :func:`training_loss`:

1. keyframes ``M``: ``diffkfc.data.sample_keyframes(lengths, rate)`` (5 % of the real
   frames, at least one, per sequence; per-frame mask);
2. condition dropout, independent per sample: keyframes dropped with probability
   ``keyframe_drop`` (no keyframes), text dropped with probability ``text_drop`` (the
   embedding replaced by zeros, which is what ``""`` encodes to) — paper: 10 % each;
3. ``t ~ U{0, …, T-1}``, ``x_t = √ᾱ_t x0 + √(1-ᾱ_t) ε``;
4. ``x̂0 = model(x_t, t, text, keyframes, pad)``.

Terms (each a mean over the entries it covers; padding never counts):

* ``simple`` (Eq. 3): ``‖(x0 - x̂0) ⊙ (1 - M)‖²`` over the real, non-keyframe feature
  entries (``M`` at feature level, so per-feature masks work; a keyframe-dropped
  sample has ``M = 0``).
* kinematic terms (MDM §3, "geometric losses") on joints recovered with
  ``diffkfc.data.features_to_positions`` from de-normalised features. The prediction
  enters as ``x̃0 = M ⊙ x0 + (1 - M) ⊙ x̂0`` — the motion a sampler outputs, keyframes
  put back — so only non-keyframe entries get gradients, while the joints of every real
  frame (which depend on the integrated root trajectory) are supervised:

  - ``pos``: ``‖FK(x̃0) - FK(x0)‖²`` per joint coordinate on real frames;
  - ``vel``: the same on joint velocities ``p[t+1] - p[t]`` (both frames real);
  - ``foot``: ``‖(p̃[t+1] - p̃[t])_feet · c_t‖²`` with ``c_t`` the ground-truth foot contact
    label (last ``len(skeleton.feet)`` feature channels, > 0.5): feet in contact don't move.
  - ``kf_world``: ``‖FK(x̃0) - FK(x0)‖²`` per joint coordinate on the *placed* keyframe
    frames only: the keyframe's pose is put back, so what this measures is whether the
    predicted root trajectory (heading and velocity integrated from frame 0) brings the
    body to where the keyframe's placement says. ``pos`` covers those frames too, but
    diluted by every other frame (~5 % keyframes); this term weighs the keyframes'
    world placement as a task of its own (weight: see :class:`LossWeights`).

Placed keyframes (models with ``config.placement``): each sampled keyframe carries its
placement (:func:`diffkfc.data.features_to_placement` of the ground truth, in the crop's
canonical frame), dropped per keyframe with probability ``placement_drop`` (default 0.2)
so that pose-only keyframes stay possible at sampling. Without ``skeleton``/``mean``/``std``
(e.g. ``LossWeights.simple_only()``) keyframes are pose-only.

Default weights are MDM's ``λ_pos = λ_vel = λ_foot = 1`` (MDM's HumanAct12 / UESTC
setting; the paper adopts the kinematic losses without giving weights).
"""
from __future__ import annotations

import contextlib
import warnings
from dataclasses import dataclass

import torch

from ..model.keyframes import Keyframes
from ..diffusion.schedule import NoiseSchedule

__all__ = ["LossWeights", "TrainingDraws", "training_loss", "training_draws", "draw_training_inputs", "loss_from_draws", "compile_loss",
           "CompiledLoss",
           "masked_mse", "kinematic_losses"]


@dataclass(frozen=True, kw_only=True)
class LossWeights:
    """Weights of the loss terms (0 switches a term off; kinematic terms then need no skeleton)."""

    simple: float = 1.0
    pos: float = 1.0
    vel: float = 1.0
    foot: float = 1.0
    kf_world: float = 1.0

    def __post_init__(self) -> None:
        for name in ("simple", "pos", "vel", "foot", "kf_world"):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or isinstance(v, bool) or v < 0:
                raise ValueError(f"LossWeights.{name} must be a number >= 0, got {v!r}")

    @property
    def kinematic(self) -> bool:
        return self.pos > 0 or self.vel > 0 or self.foot > 0 or self.kf_world > 0

    @classmethod
    def simple_only(cls) -> "LossWeights":
        return cls(pos=0.0, vel=0.0, foot=0.0, kf_world=0.0)


def masked_mse(diff: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """``Σ w · diff² / Σ w`` with ``weight`` broadcast to ``diff`` (0 when nothing is covered)."""
    weight = weight.to(diff.dtype).expand_as(diff)
    return (weight * diff.square()).sum() / weight.sum().clamp(min=1.0)


def _data_fn(name: str):
    """``diffkfc.data.<name>`` (contract), falling back to the defining submodule."""
    try:
        from .. import data

        return getattr(data, name)
    except (ImportError, AttributeError):
        if name == "features_to_positions":
            from ..data.features import features_to_positions as fn
        elif name == "features_to_placement":
            from ..data.features import features_to_placement as fn
        else:
            from ..data.keyframe_masks import sample_keyframes as fn
        return fn


def kinematic_losses(pred: torch.Tensor, target: torch.Tensor, pad: torch.Tensor, *, skeleton, mean: torch.Tensor,
                     std: torch.Tensor, placed: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """``pos``, ``vel``, ``foot`` and, given ``placed`` (bool ``[B, N]``, the placed keyframes),
    ``kf_world`` (see the module docstring) for normalised features ``[B, N, F]``."""
    features_to_positions = _data_fn("features_to_positions")
    mean = torch.as_tensor(mean, dtype=torch.float32, device=pred.device)
    std = torch.as_tensor(std, dtype=torch.float32, device=pred.device)
    p_pred = features_to_positions(pred.float() * std + mean, skeleton)  # [B, N, J, 3]
    gt = target.float() * std + mean
    p_gt = features_to_positions(gt, skeleton)
    frame_w = pad[:, :, None, None]
    pair_w = (pad[:, 1:] & pad[:, :-1])[:, :, None, None]
    v_pred = p_pred[:, 1:] - p_pred[:, :-1]
    v_gt = p_gt[:, 1:] - p_gt[:, :-1]
    feet = list(_skeleton(skeleton).feet)
    contact = gt[:, :-1, gt.shape[-1] - len(feet):] > 0.5  # [B, N-1, K], label of displacement t -> t+1
    foot_w = (contact & pair_w[..., 0, 0, None])[..., None]  # [B, N-1, K, 1]
    out = {
        "pos": masked_mse(p_pred - p_gt, frame_w),
        "vel": masked_mse(v_pred - v_gt, pair_w),
        "foot": masked_mse(v_pred.index_select(2, _index_on(feet, v_pred.device)), foot_w),
    }
    if placed is not None:
        out["kf_world"] = masked_mse(p_pred - p_gt, (placed & pad)[:, :, None, None])
    return out


def _stat(v, device) -> torch.Tensor:
    return torch.as_tensor(v, dtype=torch.float32, device=device)


def _skeleton(skeleton):
    from ..data.skeleton import get_skeleton

    return get_skeleton(skeleton)


_INDEX_CACHE: dict[tuple[tuple[int, ...], torch.device], torch.Tensor] = {}


def _index_on(values, device: torch.device) -> torch.Tensor:
    """``values`` (ints) as an index tensor on ``device``, made once: indexing with the
    list itself copies it to the device on every step (a synchronising host copy)."""
    key = (tuple(int(v) for v in values), torch.device(device))
    if torch.compiler.is_compiling():
        # a constant of the graph: a cached tensor made inside it would be a graph output,
        # which CUDA graphs (reduce-overhead) overwrite on the next replay
        return torch.tensor(key[0], dtype=torch.long, device=device)
    idx = _INDEX_CACHE.get(key)
    if idx is None:
        idx = _INDEX_CACHE[key] = torch.tensor(key[0], dtype=torch.long, device=device)
    return idx


def _draw(kind: str, shape, generator: torch.Generator | None, device: torch.device, **kw) -> torch.Tensor:
    gen_device = generator.device if generator is not None else device
    if kind == "rand":
        out = torch.rand(shape, generator=generator, device=gen_device)
    elif kind == "randn":
        out = torch.randn(shape, generator=generator, device=gen_device)
    elif kind == "seeds":  # 32-bit words (int32)
        out = torch.randint(-(1 << 31), (1 << 31) - 1, shape, generator=generator, device=gen_device,
                            dtype=torch.int32)
    else:
        out = torch.randint(kw["high"], shape, generator=generator, device=gen_device)
    return out.to(device)


@dataclass(frozen=True)
class TrainingDraws:
    """Every random draw of one training step (:func:`draw_training_inputs`), so that the
    rest of the loss (:func:`loss_from_draws`) is a pure tensor function that
    ``torch.compile`` can take whole (a ``torch.Generator`` cannot be traced).

    Attributes:
        keyframes: the keyframes before dropout (sampled, or the caller's).
        keep_placement: bool ``[B, N]``, keyframes that keep their placement (``None``
            when the model takes no placement or the keyframes already carry one).
        drop_kf, drop_txt: bool ``[B]``, condition dropout.
        t: int64 ``[B]`` diffusion steps.
        noise: ``[B, N, F]`` ε.
        dropout_seeds: int32 ``[S]``, one seed per dropout site of the network for its hash
            dropout (:mod:`diffkfc.model.dropout`), drawn last; ``None``: torch's dropout.
    """

    keyframes: Keyframes
    keep_placement: torch.Tensor | None
    drop_kf: torch.Tensor
    drop_txt: torch.Tensor
    t: torch.Tensor
    noise: torch.Tensor
    dropout_seeds: torch.Tensor | None = None


def _placement_on(model, skeleton, mean, std) -> bool:
    # placed keyframes need the skeleton and statistics; without them keyframes stay pose-only
    for attr in ("_orig_mod", "module", "_orig_mod"):  # torch.compile / DDP wrappers, either order
        model = getattr(model, attr, model)
    config = getattr(model, "config", None)
    return bool(getattr(config, "placement", False)) and skeleton is not None and mean is not None and std is not None


def _check_loss_args(batch, text_emb, weights, skeleton, mean, std, rates) -> None:
    b = batch.features.shape[0]
    if not isinstance(weights, LossWeights):
        raise TypeError(f"training_loss: weights must be a LossWeights, got {type(weights).__name__}")
    if weights.kinematic and (skeleton is None or mean is None or std is None):
        raise ValueError("training_loss: kinematic losses need skeleton, mean and std (or LossWeights.simple_only())")
    for name, p in rates.items():
        if not 0.0 <= float(p) <= 1.0:
            raise ValueError(f"training_loss: {name} must lie in [0, 1], got {p}")
    if text_emb.shape[0] != b:
        raise ValueError(f"training_loss: text_emb must have B = {b} rows, got {tuple(text_emb.shape)}")


def draw_training_inputs(
    batch,
    schedule: NoiseSchedule,
    *,
    placement: bool = False,
    keyframe_rate: float = 0.05,
    keyframe_drop: float = 0.1,
    text_drop: float = 0.1,
    generator: torch.Generator | None = None,
    keyframes: Keyframes | None = None,
    t: torch.Tensor | None = None,
    placement_drop: float = 0.2,
    dropout_sites: int = 0,
) -> TrainingDraws:
    """Steps 1–3 of the module docstring: the random draws of one step, in a fixed order
    (keyframes, placement kept, keyframe / text dropout, ``t``, ε, then ``dropout_sites``
    hash-dropout seeds, none by default), all on the device and without a host sync.
    ``placement``: whether the model takes placed keyframes."""
    x0 = batch.features
    b, n, _ = x0.shape
    device = x0.device
    if keyframes is None:  # paper: 5 % of the frames at random, at least one
        from ..data.keyframe_masks import sample_keyframes_device

        lengths = batch.lengths.to(generator.device if generator is not None else device)
        key_mask = sample_keyframes_device(lengths, keyframe_rate, generator=generator, n_frames=n)
        keyframes = Keyframes._derived(key_mask.to(device), x0)
    keep = None
    if placement and not keyframes.has_placement:
        keep = _draw("rand", (b, n), generator, device) >= placement_drop
    drop_kf = _draw("rand", (b,), generator, device) < keyframe_drop
    drop_txt = _draw("rand", (b,), generator, device) < text_drop
    if t is None:
        t = _draw("randint", (b,), generator, device, high=schedule.num_steps)
    else:  # given: checked here, once (on the CPU; the forward process does not read it back)
        t = schedule._check_t(t, b)
    noise = _draw("randn", x0.shape, generator, device).to(x0.dtype)
    seeds = _draw("seeds", (int(dropout_sites),), generator, device) if dropout_sites else None
    return TrainingDraws(keyframes, keep, drop_kf, drop_txt, t, noise, seeds)


def loss_from_draws(
    model,
    x0: torch.Tensor,
    pad: torch.Tensor,
    text_emb: torch.Tensor,
    draws: TrainingDraws,
    schedule: NoiseSchedule,
    *,
    skeleton=None,
    mean=None,
    std=None,
    weights: LossWeights = LossWeights(),
    amp_dtype: torch.dtype | None = None,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Step 4 and the terms, given the draws: no randomness, no host sync, no argument
    checks (:func:`training_loss` makes them), so ``torch.compile`` takes it as one graph —
    the network, the forward process and the kinematic losses together
    (:class:`~diffkfc.training.loop.TrainStep` with ``compile``). ``amp_dtype``: the
    network runs under ``torch.autocast`` of that dtype (``None``: as called)."""
    device = x0.device
    keyframes = draws.keyframes
    if draws.keep_placement is not None:
        raw = x0.float() * _stat(std, device) + _stat(mean, device)
        placement = _data_fn("features_to_placement")(raw, skeleton).to(x0.dtype)
        keyframes = Keyframes._derived(keyframes.mask, keyframes.values, placement,
                                       keyframes.frame_mask() & draws.keep_placement)
    # 2. condition dropout, independent: keyframes (CFG on keyframes, paper) and text
    keyframes = keyframes.drop(draws.drop_kf)
    text_emb = text_emb.to(device).masked_fill(draws.drop_txt[:, None], 0.0)
    # 3. forward process, 4. denoiser
    x_t = schedule.add_noise(x0, draws.noise, draws.t, check_values=False)  # checked when drawn
    amp = (torch.autocast(device.type, dtype=amp_dtype) if amp_dtype is not None else contextlib.nullcontext())
    with amp:
        if draws.dropout_seeds is None:
            pred = model(x_t, draws.t, text_emb, keyframes, pad)
        else:
            pred = model(x_t, draws.t, text_emb, keyframes, pad, dropout_seeds=draws.dropout_seeds)

    fmask = keyframes.feature_mask()
    target_w = (~fmask) & pad[..., None]  # (1 - M), padding excluded
    pred = pred.float()
    terms: dict[str, torch.Tensor] = {"simple": masked_mse(pred - x0.float(), target_w)}  # Eq. 3
    loss = weights.simple * terms["simple"]
    if weights.kinematic:
        composed = torch.where(fmask, x0.float(), pred)
        placed = keyframes.placed if weights.kf_world > 0 and keyframes.has_placement else None
        kin = kinematic_losses(composed, x0, pad, skeleton=skeleton, mean=mean, std=std, placed=placed)
        for name in ("pos", "vel", "foot", "kf_world"):
            if name not in kin:
                continue
            w = getattr(weights, name)
            if w > 0:
                terms[name] = kin[name]
                loss = loss + w * kin[name]
    out = {"loss": loss.detach()}
    out.update({k: v.detach() for k, v in terms.items()})
    return loss, out


def compile_loss(backend: str = "inductor", mode: str = "", dynamic: bool | None = None,
                 options: dict | None = None):
    """:func:`loss_from_draws` under ``torch.compile``: the network's forward and backward,
    the forward process and the kinematic losses as one graph per shape (Inductor fuses the
    element-wise work of all of them; ``mode="reduce-overhead"`` replays each as a CUDA
    graph). Pass it as ``loss_fn`` to :func:`training_loss`.

    If the compiler fails on the whole loss (torch 2.11's Inductor did, generating Triton
    code for it on an H200: "list indices must be integers or slices, not NoneType" in
    ``index_expr``, pytorch/pytorch#180221: a cumsum over 129 or more frames of an input
    with a broadcast operand, which the root integration of
    :func:`diffkfc.data.features_to_positions` no longer builds), the step warns once and
    from then on compiles the network alone, the loss around it eager (:class:`CompiledLoss`).

    ``options``: Inductor settings (``torch.compile(options=...)``, e.g. ``{"combo_kernels":
    True}``), over :func:`inductor_workarounds`; with a ``mode`` too, the mode's own settings
    are added to them (torch.compile takes one or the other)."""
    return CompiledLoss(backend, mode, dynamic, options)


def _compiler_failures() -> tuple[type, ...]:
    kinds: list[type] = []
    try:
        from torch._dynamo.exc import BackendCompilerFailed

        kinds.append(BackendCompilerFailed)
    except ImportError:  # pragma: no cover - every supported torch has it
        pass
    try:
        from torch._inductor.exc import InductorError

        kinds.append(InductorError)
    except ImportError:  # older torch: Inductor's errors arrive as BackendCompilerFailed
        pass
    return tuple(kinds)


def raise_recompile_limit(limit: int) -> None:
    """Keep at least ``limit`` compiled graphs per function (never lowers the setting). Past
    Dynamo's limit (8 by default) a ``dynamic=False`` function runs eagerly from then on."""
    import torch._dynamo.config as dynamo_config

    for name in ("recompile_limit", "cache_size_limit"):  # the name changed across torch versions
        if hasattr(dynamo_config, name):
            setattr(dynamo_config, name, max(getattr(dynamo_config, name), int(limit)))


def compile_dynamic(shapes: str, length_bucket: int) -> bool | None:
    """``torch.compile``'s ``dynamic`` for ``TrainConfig.compile_shapes``: ``"auto"`` is Dynamo's
    automatic choice with length buckets (the first length static, a dynamic graph from the
    second on) and dynamic without; ``"static"`` a graph per length; ``"dynamic"`` one graph."""
    if shapes not in ("auto", "static", "dynamic"):
        raise ValueError(f"compile_dynamic: shapes must be auto, static or dynamic, got {shapes!r}")
    return {"auto": None if length_bucket else True, "static": False, "dynamic": True}[shapes]


def padded_length_count(max_frames: int, bucket: int, offset: int = 2) -> int:
    """How many padded lengths ``collate_motions(pad_multiple=bucket, pad_offset=offset,
    max_frames=max_frames)`` can give: the multiples of ``bucket`` up to ``max_frames + offset``,
    and ``max_frames`` itself (at most)."""
    if bucket < 1 or max_frames < 1:
        raise ValueError(f"padded_length_count: max_frames and bucket must be >= 1, got {max_frames}, {bucket}")
    return -(-(int(max_frames) + int(offset) % int(bucket)) // int(bucket)) + 1


def inductor_workarounds(backend: str) -> dict:
    """Inductor settings the training step needs on the installed torch: ``{}`` for another
    backend or a torch without the setting.

    - ``triton.mix_order_reduction`` off. torch 2.11's mix-order reductions (the LayerNorm
      backward's row and column sums as one kernel) print their workspace slice without
      brackets once the length is symbolic (``workspace_0[0 * 8 + 4*s40 * 512 : ...]``, for
      ``(8 + 4*s40) * 512``), and the dynamic graph that takes every padded length after the
      second fails at run time: "shape '[776, 512]' is invalid for input of size 8" (H100,
      2026-12-22; pytorch/pytorch#168117 notes the printing of such expressions as unfinished).
    """
    if backend != "inductor":
        return {}
    try:
        from torch._inductor import config as inductor_config
    except ImportError:  # pragma: no cover - every supported torch has Inductor
        return {}
    return {"triton.mix_order_reduction": False} if hasattr(inductor_config.triton, "mix_order_reduction") else {}


def compile_options(backend: str, mode: str = "", options: dict | None = None) -> dict:
    """``torch.compile`` keywords for ``mode`` and Inductor ``options`` with
    :func:`inductor_workarounds` under them (``options`` win): ``{"mode": mode}`` alone where
    there is nothing to set, else ``{"options": ...}`` with the mode's own settings included
    (torch.compile takes one or the other)."""
    merged = {**inductor_workarounds(backend), **(options or {})}
    if not merged:
        return {"mode": mode} if mode else {}
    from torch._inductor import list_mode_options

    return {"options": {**(list_mode_options(mode) if mode else {}), **merged}}


class CompiledLoss:
    """:func:`loss_from_draws`, compiled whole; after a compiler failure on it, the network
    alone compiled (the measured configuration of ``benchmarks/RESULTS.md``'s 40.8 ms H200
    step) and the rest eager. ``fallback`` is ``None`` or the failure's message."""

    def __init__(self, backend: str = "inductor", mode: str = "", dynamic: bool | None = None,
                 options: dict | None = None) -> None:
        self._kw = {"backend": backend, "dynamic": dynamic, **compile_options(backend, mode, options)}
        self._whole = torch.compile(loss_from_draws, **self._kw)
        self._nets: dict[int, tuple[torch.nn.Module, torch.nn.Module]] = {}
        self.fallback: str | None = None

    def _net(self, model: torch.nn.Module) -> torch.nn.Module:
        if id(model) not in self._nets:
            self._nets[id(model)] = (model, torch.compile(model, **self._kw))
        return self._nets[id(model)][1]

    def __call__(self, model, *args, **kwargs):
        if self.fallback is None:
            try:
                return self._whole(model, *args, **kwargs)
            except _compiler_failures() as exc:  # raised while compiling: nothing has run
                lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip() and not ln.startswith(
                    ("Set TORCHDYNAMO", "For even more", "You can suppress"))]
                self.fallback = f"{type(exc).__name__}: {' '.join(lines[:2])[:300]}"
                warnings.warn(f"torch.compile failed on the whole training loss ({self.fallback}); "
                              "compiling the network alone from now on", RuntimeWarning, stacklevel=2)
        return loss_from_draws(self._net(model), *args, **kwargs)


def training_loss(
    model,
    batch,
    text_emb: torch.Tensor,
    schedule: NoiseSchedule,
    *,
    skeleton=None,
    mean=None,
    std=None,
    weights: LossWeights = LossWeights(),
    keyframe_rate: float = 0.05,
    keyframe_drop: float = 0.1,
    text_drop: float = 0.1,
    generator: torch.Generator | None = None,
    keyframes: Keyframes | None = None,
    t: torch.Tensor | None = None,
    placement_drop: float = 0.2,
    amp_dtype: torch.dtype | None = None,
    loss_fn=None,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Loss of one batch (module docstring). Returns ``(loss, terms)``.

    Args:
        model: a :class:`~diffkfc.model.DiffKFC` (or anything with its ``forward``).
        batch: a ``MotionBatch`` (``features`` ``[B, N, F]`` normalised, ``lengths``,
            ``mask`` ``[B, N]`` True = real).
        text_emb: ``[B, E]`` caption embeddings.
        schedule: the forward process.
        skeleton, mean, std: skeleton and de-normalisation statistics ``[F]``; needed
            only when a kinematic weight is > 0.
        weights: :class:`LossWeights`.
        keyframe_rate: fraction of real frames chosen as keyframes (at least 1).
        keyframe_drop, text_drop: per-sample dropout probabilities (independent).
        generator: source of every random draw (keyframes, dropout, t, noise).
        keyframes: use these keyframes (before dropout) instead of sampling them —
            e.g. per-feature masks for body-part training.
        t: use these steps instead of drawing them.
        placement_drop: for a model with ``config.placement``, the probability that a
            sampled keyframe is given without its placement (pose only).
        amp_dtype: run the network under ``torch.autocast`` of this dtype.
        loss_fn: :func:`loss_from_draws` or a compiled version of it (default: eager).

    The draws come from :func:`draw_training_inputs`, the rest from ``loss_fn``.
    ``terms`` holds detached 0-d tensors on the loss's device (read them back only when
    logging: no host sync per step): ``loss``, ``simple`` and the enabled kinematic terms.
    """
    x0, pad, draws = training_draws(model, batch, text_emb, schedule, skeleton=skeleton, mean=mean, std=std,
                                    weights=weights, keyframe_rate=keyframe_rate, keyframe_drop=keyframe_drop,
                                    text_drop=text_drop, generator=generator, keyframes=keyframes, t=t,
                                    placement_drop=placement_drop)
    return (loss_fn or loss_from_draws)(model, x0, pad, text_emb, draws, schedule, skeleton=skeleton, mean=mean,
                                        std=std, weights=weights, amp_dtype=amp_dtype)


def training_draws(
    model,
    batch,
    text_emb: torch.Tensor,
    schedule: NoiseSchedule,
    *,
    skeleton=None,
    mean=None,
    std=None,
    weights: LossWeights = LossWeights(),
    keyframe_rate: float = 0.05,
    keyframe_drop: float = 0.1,
    text_drop: float = 0.1,
    generator: torch.Generator | None = None,
    keyframes: Keyframes | None = None,
    t: torch.Tensor | None = None,
    placement_drop: float = 0.2,
    dropout_sites: int = 0,
) -> tuple[torch.Tensor, torch.Tensor, TrainingDraws]:
    """The first half of :func:`training_loss` (same arguments, and ``dropout_sites``
    hash-dropout seeds to draw, :func:`draw_training_inputs`): its checks and draws.
    Returns ``(x0, pad, draws)``, what :func:`loss_from_draws` takes besides the model, text
    and schedule — the split a whole-step CUDA graph needs (the draws stay outside it,
    :mod:`diffkfc.training.graphs`)."""
    _check_loss_args(batch, text_emb, weights, skeleton, mean, std,
                     {"keyframe_drop": keyframe_drop, "text_drop": text_drop, "keyframe_rate": keyframe_rate})
    x0 = batch.features
    pad = batch.mask.to(x0.device)
    draws = draw_training_inputs(batch, schedule, placement=_placement_on(model, skeleton, mean, std),
                                 keyframe_rate=keyframe_rate, keyframe_drop=keyframe_drop, text_drop=text_drop,
                                 generator=generator, keyframes=keyframes, t=t, placement_drop=placement_drop,
                                 dropout_sites=dropout_sites)
    return x0, pad, draws
