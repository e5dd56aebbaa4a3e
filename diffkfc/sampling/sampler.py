"""The sampling loop: text (+ keyframes) → motion features (SPEC §4; paper Eq. 3–5).

One function, :func:`sample`, and a :class:`Sampler` that holds a model, its noise
schedule, text encoder and dataset statistics (``Sampler.from_checkpoint``). The model
never runs the loop (STYLE item 10); each step is

1. (``mode="inpaint"``) the keyframe entries of ``x_t`` are replaced by a draw of
   ``q(x_t | x0 = kf) = N(√ᾱ_t·kf, (1 − ᾱ_t)·I)``;
2. ONE batched ``model.denoise`` over every guided pass (conditions stacked along the
   batch with ``Condition.cat``; the conditions come from ``encode_condition``, run once
   per sample before the loop);
3. the guided ``x̂0`` (:func:`diffkfc.sampling.guidance.combine`);
4. transition guidance / MDM-grad as the scheduler's ``mean_shift`` (Eq. 5, see
   :mod:`diffkfc.sampling.guidance` for the sign and the two gradient forms);
5. ``scheduler.step`` (DDPM posterior, or DDIM) → ``x_{t−1}``.

Noise. With ``seeds`` (one int per row, or one int: row ``b`` gets ``seed + b``) every row
draws its noise from its own counter-based stream (:mod:`diffkfc.sampling.noise`: Philox
keyed by the row's seed, counter = draw number and element), in a fixed order (initial
``x_T``, then per step the inpainting draw, then the step noise), all rows in one
vectorised draw: a row's motion does not depend on the batch it is in or on the padded
length (up to float reduction order).

Precision. ``precision="bf16"`` runs the network under bf16 autocast;
``precision="bf16-true"`` (default on CUDA) runs it on a bf16 copy of the weights with bf16 activations
throughout (LayerNorm and the residual stream too: half the memory traffic of autocast,
whose LayerNorms and residual sums stay float32); in both ``x_t``, the noise, guidance and
the scheduler stay float32.

Compilation. ``compile`` (``Sampler(compile=...)``) runs the denoiser through
``torch.compile`` (fused LayerNorm / residual / GELU kernels); it composes with graphs.

Graphs. Nothing in the loop reads a device value back (scheduler coefficients are host
floats per step; checks run once before the loop), so the whole loop can be recorded as
one CUDA graph and replayed (``graph``; :mod:`diffkfc.sampling.graph`).
With ``generator`` (one ``torch.Generator``) the whole batch is drawn at once (faster, but
a row's noise then depends on the batch). Generators live on the sampling device.

Gradients. The loop runs under ``torch.inference_mode()``, except when exact transition
guidance (or exact MDM-grad) is active: then the loop runs under ``torch.no_grad()`` (inference tensors cannot be
saved for backward) and the denoiser call of a guided step under ``torch.enable_grad()``.
"""
from __future__ import annotations

import contextlib
import os
import sys
from collections import OrderedDict
from pathlib import Path
from typing import Callable, Sequence

import torch

from . import guidance as G
from .settings import SampleResult, SampleSettings

__all__ = ["Sampler", "sample", "make_scheduler", "check_inputs", "resolve_precision", "resolve_graph", "PRECISIONS",
           "DEFAULT_MAX_LENGTH"]

PRECISIONS = ("fp32", "bf16", "bf16-true")
COMPILE_MODES = (None, "default", "max-autotune-no-cudagraphs")  # DIFFKFC_COMPILE_MODE (no CUDA-graph modes)

# HumanML3D's longest motion (196 frames at 20 fps): the limit of checkpoints that do not
# record the longest motion they were trained on.
DEFAULT_MAX_LENGTH = 196


# ----------------------------------------------------------------------------- schedulers


def make_scheduler(settings: SampleSettings, schedule=None):
    """The scheduler ``settings`` ask for, with its timesteps set."""
    from diffkfc.diffusion.schedule import NoiseSchedule
    from diffkfc.diffusion.schedulers import DDIMScheduler, DDPMScheduler

    schedule = NoiseSchedule() if schedule is None else schedule
    if settings.sampler == "ddpm":
        sched = DDPMScheduler(schedule)
    else:
        sched = DDIMScheduler(schedule, eta=float(settings.eta))
    n = settings.num_steps_or_default
    sched.set_timesteps(int(n) if n is not None else _num_train_steps(sched))
    return sched


def _alphas_cumprod(scheduler) -> torch.Tensor:
    for owner in (getattr(scheduler, "schedule", None), scheduler):
        acp = getattr(owner, "alphas_cumprod", None)
        if acp is not None:
            return acp.detach().to("cpu", torch.float64)
    raise TypeError(f"{type(scheduler).__name__}: no alphas_cumprod (expected scheduler.schedule.alphas_cumprod)")


def _num_train_steps(scheduler) -> int:
    return int(_alphas_cumprod(scheduler).shape[0])


def _timesteps(scheduler) -> list[int]:
    return [int(t) for t in torch.as_tensor(scheduler.timesteps).tolist()]


def resolve_precision(precision: str | None, device) -> str:
    """``"fp32"``, ``"bf16"`` or ``"bf16-true"``; ``None`` / ``"auto"``: bf16-true on CUDA
    (measured 1.3x faster than autocast at batch 512 on an H100), fp32 elsewhere."""
    if precision is None or precision == "auto":
        return "bf16-true" if torch.device(device).type == "cuda" else "fp32"
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {PRECISIONS} or 'auto', got {precision!r}")
    return precision


def resolve_graph(graph: bool | str | None, device) -> bool | str:
    """Whether a call records / replays its loop as a CUDA graph (``Sampler`` doc):
    ``True``, ``False``, ``"emulate"``, or ``"auto"`` (record a signature the second time
    it is sampled). ``None``: ``"auto"`` on CUDA, ``False`` elsewhere; the environment's
    ``DIFFKFC_CUDA_GRAPH=0`` / ``1`` turns it off / always on."""
    cuda = torch.device(device).type == "cuda"
    if graph is None or graph == "auto":
        env = os.environ.get("DIFFKFC_CUDA_GRAPH", "")
        if not cuda or env == "0":
            return False
        return True if env == "1" else "auto"
    if graph is True and not cuda:
        raise ValueError(f"graph=True needs a CUDA device; the model is on {torch.device(device)}")
    if graph not in (True, False, "emulate"):
        raise ValueError(f"graph must be True, False, 'auto' or None, got {graph!r}")
    return graph


# ----------------------------------------------------------------------------- noise


class _Noise:
    """Standard normal draws ``[B, N, D]`` (zeros on padding), per row or per batch.

    Per row (``keys``, from :func:`diffkfc.sampling.noise.seed_keys`): draw ``k`` of row
    ``b`` is :func:`diffkfc.sampling.noise.row_normal` keyed by ``(seeds[b], k)`` — one
    vectorised counter-based draw for the whole batch; a row's frames ``[0, length)`` do
    not depend on the batch or on ``N``. ``pad`` ``[B, N, 1]`` (``None``: no padding).
    """

    def __init__(self, *, n: int, d: int, dtype, keys=None, pad: torch.Tensor | None = None,
                 generator: torch.Generator | None = None, batch: int = 0, device=None) -> None:
        self.n, self.d, self.dtype = n, d, dtype
        self.keys, self.pad, self.batch_gen = keys, pad, generator
        self.batch, self.device = batch, device
        self.count = 0

    def draw(self) -> torch.Tensor:
        if self.keys is None:
            g = self.batch_gen
            z = torch.randn(self.batch, self.n, self.d, generator=g, device=g.device, dtype=self.dtype)
            z = z.to(self.device)
        else:
            from .noise import row_normal

            z = row_normal(self.keys, self.count, self.n, self.d, self.dtype)
            self.count += 1
        return z if self.pad is None else z * self.pad


# ----------------------------------------------------------------------------- checks


def _as_lengths(lengths) -> list[int]:
    if isinstance(lengths, torch.Tensor):
        if lengths.dtype.is_floating_point or lengths.dim() != 1:
            raise ValueError(f"lengths must be a 1-D integer tensor, got {lengths.dtype} {tuple(lengths.shape)}")
        lengths = lengths.tolist()
    if isinstance(lengths, (int, str)) or not hasattr(lengths, "__iter__"):
        raise ValueError(f"lengths must be a list of ints (one per text), got {lengths!r}")
    out = []
    for i, n in enumerate(lengths):
        if isinstance(n, bool) or not isinstance(n, int) and not (hasattr(n, "__index__")):
            raise ValueError(f"lengths[{i}] must be an int, got {n!r}")
        n = int(n)
        if n < 1:
            raise ValueError(f"lengths[{i}] must be >= 1 (frames), got {n}")
        out.append(n)
    if not out:
        raise ValueError("lengths must not be empty")
    return out


def check_inputs(texts, lengths, keyframes, *, feature_dim: int, text_emb=None, text_dim: int | None = None,
                 seeds=None, max_length: int | None = None) -> tuple[list[str] | None, list[int], int, list[int] | None]:
    """Validate a request before any work; returns ``(texts, lengths, N, seeds)``.

    Raises ``ValueError``/``TypeError`` naming the argument: empty text, length < 1 or
    above ``max_length``, keyframes of the wrong shape or feature size, a keyframe at a
    frame ``>= lengths[b]``, NaN keyframe values (``Keyframes`` itself), bad seeds.
    """
    lengths = _as_lengths(lengths)
    b = len(lengths)
    if max_length is not None and max(lengths) > max_length:
        i = max(range(b), key=lambda k: lengths[k])
        raise ValueError(f"lengths[{i}] = {lengths[i]} exceeds the model's maximum of {max_length} frames "
                         "(the longest motion it was trained on; raise it deliberately with max_length / --max-length)")
    if text_emb is None:
        if texts is None or isinstance(texts, str):
            raise TypeError("texts must be a list of str (one per motion)" + ("" if texts is None else ", got a single str"))
        texts = list(texts)
        for i, t in enumerate(texts):
            if not isinstance(t, str):
                raise TypeError(f"texts[{i}] must be a str, got {type(t).__name__}")
            if not t.strip():
                raise ValueError(f"texts[{i}] is empty; give a description of the motion")
        if len(texts) != b:
            raise ValueError(f"texts has {len(texts)} entries but lengths has {b}")
    else:
        if not isinstance(text_emb, torch.Tensor) or text_emb.dim() != 2 or text_emb.shape[0] != b:
            raise ValueError(f"text_emb must be [B={b}, E], got {tuple(getattr(text_emb, 'shape', ()))}")
        if text_dim is not None and text_emb.shape[1] != text_dim:
            raise ValueError(f"text_emb must be [B, E={text_dim}], got {tuple(text_emb.shape)}")
        if not torch.isfinite(text_emb).all():
            raise ValueError("text_emb holds NaN/inf")
        if texts is not None:
            texts = list(texts)
            if len(texts) != b:
                raise ValueError(f"texts has {len(texts)} entries but lengths has {b}")
    n = max(lengths)
    if keyframes is not None:
        from diffkfc.model.keyframes import Keyframes

        if not isinstance(keyframes, Keyframes):
            raise TypeError(f"keyframes must be a diffkfc.model.Keyframes, got {type(keyframes).__name__}")
        kb, kn, kd = keyframes.values.shape
        if kb != b:
            raise ValueError(f"keyframes has batch {kb} but lengths has {b}")
        if kd != feature_dim:
            raise ValueError(f"keyframes.values must have feature size {feature_dim} (the model's), got {kd}")
        if kn < n:
            raise ValueError(f"keyframes cover {kn} frames but the longest motion has {n} (lengths)")
        fm = keyframes.frame_mask()
        beyond = fm & (torch.arange(kn, device=fm.device)[None] >= torch.tensor(lengths, device=fm.device)[:, None])
        if bool(beyond.any()):
            r, f = (int(v) for v in beyond.nonzero()[0])
            raise ValueError(f"keyframes: row {r} has a keyframe at frame {f}, beyond its length lengths[{r}] = {lengths[r]}")
        n = kn
    if seeds is not None:
        if isinstance(seeds, bool):
            raise ValueError(f"seed must be an int, got {seeds!r}")
        if isinstance(seeds, int):
            seeds = [seeds + i for i in range(b)]
        seeds = list(seeds)
        if len(seeds) != b or any(isinstance(s, bool) or not isinstance(s, int) for s in seeds):
            raise ValueError(f"seeds must be one int or {b} ints, got {seeds!r}")
        seeds = [int(s) for s in seeds]
    return texts, lengths, n, seeds


# ----------------------------------------------------------------------------- sampler


class Sampler:
    """A model with what it needs to sample: noise schedule, text encoder, statistics.

    Args (keyword-only after ``model``):
        schedule: a ``diffkfc.diffusion.NoiseSchedule`` (default: 1000 cosine steps).
        text_encoder: turns texts into embeddings (``TextEncoder``); optional when every
            call passes ``text_emb``.
        mean, std: ``[D]`` dataset statistics, to return de-normalised features.
        skeleton: skeleton name (for joints / exports); model_id: recorded in outputs.
        max_length: the longest motion accepted (default: none). ``from_checkpoint`` takes
            the checkpoint's recorded ``max_length`` (the longest training motion), or
            :data:`DEFAULT_MAX_LENGTH` for checkpoints that predate the record.
        precision: ``"bf16"`` runs the network (encoder and decoder) under
            ``torch.autocast(bfloat16)``, while ``x_t``, the noise, the guidance and the
            scheduler maths stay float32; ``"fp32"`` runs everything in float32 (in the
            weights' dtype for a model cast to bf16); ``None`` / ``"auto"``: bf16-true on
            CUDA, fp32 elsewhere. ``"bf16-true"``: the network on a bf16 copy of the weights
            (made once, remade when the weights change), bf16 activations throughout;
            ``x_t`` and the scheduler maths float32. ``sample(precision=...)`` overrides it
            per call.
        compile: run the denoiser through ``torch.compile``: ``True`` (inductor) or a
            backend name (e.g. ``"aot_eager"``); ``False`` / ``None``: eager. The first call
            of each new shape compiles (tens of seconds for ``paper``). Inductor's mode is
            ``DIFFKFC_COMPILE_MODE`` (``default`` or ``max-autotune-no-cudagraphs``, which
            also times Triton GEMM tiles against cuBLAS for the small batches; minutes).
        graph: record the whole sampling loop (every step, CFG pass and guidance) as one
            CUDA graph per input signature and replay it (:mod:`diffkfc.sampling.graph`):
            ``True`` (CUDA only), ``False``, or ``None`` / ``"auto"`` (the default): on
            CUDA, a signature (batch, length, settings) is recorded the second time it is
            sampled and replayed from then on — a one-off call runs eagerly (recording
            costs about one more eager run), repeated calls and ``--jobs`` batches (padded
            so that frames + the 2 condition tokens are a multiple of
            :data:`~diffkfc.sampling.jobs.GRAPH_FRAME_BUCKET`) replay at the GPU's
            rate (measured 5x faster at batch 1); off on the CPU (:func:`resolve_graph`).
            Calls with a ``generator``, exact transition guidance or ``return_history`` run
            eagerly. Outputs equal the eager loop's (same kernels, same order).
    """

    def __init__(self, model: torch.nn.Module, *, schedule=None, text_encoder=None, mean=None, std=None,
                 skeleton: str | None = None, model_id: str = "", max_length: int | None = None,
                 precision: str | None = None, graph: bool | str | None = None,
                 compile: bool | str | None = None) -> None:
        if compile not in (None, True, False) and not isinstance(compile, str):
            raise ValueError(f"compile must be True, False, None or a torch.compile backend name, got {compile!r}")
        self.compile = compile or None
        if precision is not None:
            resolve_precision(precision, "cpu")  # validate now
        if graph not in (None, True, False, "emulate", "auto"):
            raise ValueError(f"graph must be True, False, 'auto' or None, got {graph!r}")
        self.precision = precision
        self.graph = graph
        self.model = model
        self.schedule = schedule
        self.text_encoder = text_encoder
        self.mean = None if mean is None else torch.as_tensor(mean, dtype=torch.float32)
        self.std = None if std is None else torch.as_tensor(std, dtype=torch.float32)
        self.skeleton = skeleton
        self.model_id = model_id
        self.max_length = max_length

    @classmethod
    def from_checkpoint(cls, path: str | Path, *, device: str | torch.device = "cpu", use_ema: bool = True,
                        text_encoder=None, max_length: int | None = None, precision: str | None = None,
                        graph: bool | str | None = None, compile: bool | str | None = None) -> "Sampler":
        """Load ``path`` — a checkpoint directory, or a training run directory (its newest
        checkpoint, :func:`~diffkfc.model.checkpoint.resolve_checkpoint`) — and its text encoder.

        ``max_length`` raises (or lowers) the longest motion accepted, which defaults to
        the checkpoint's recorded maximum.
        """
        from diffkfc.model.checkpoint import load_checkpoint, resolve_checkpoint

        path = resolve_checkpoint(path, what="checkpoint")
        ck = load_checkpoint(path, device=device, use_ema=use_ema)
        cfg = ck.config
        if text_encoder is None:
            from diffkfc.model.text import make_text_encoder

            name = _text_encoder_name(cfg, ck.model)
            # the language model on the sampling GPU (jobs encode every new caption of a batch)
            on_gpu = name in ("minilm", "clip") and torch.device(device).type == "cuda"
            text_encoder = make_text_encoder(name, **({"device": str(device)} if on_gpu else {}))
        model_id = str(cfg.get("model_id") or Path(path).resolve().name)
        return cls(ck.model, text_encoder=text_encoder, mean=cfg.get("mean"), std=cfg.get("std"),
                   skeleton=cfg.get("skeleton"), model_id=model_id,
                   max_length=int(max_length or cfg.get("max_length") or DEFAULT_MAX_LENGTH), precision=precision,
                   graph=graph, compile=compile)

    @property
    def feature_dim(self) -> int:
        return int(self.model.config.feature_dim)

    @property
    def device(self) -> torch.device:
        return next(self.model.parameters()).device

    def sample(self, texts: Sequence[str] | None, lengths, *, keyframes=None,
               settings: SampleSettings | None = None, text_emb: torch.Tensor | None = None,
               seeds: int | Sequence[int] | None = None, generator: torch.Generator | None = None,
               scheduler=None, callback: Callable[[int, int], None] | None = None,
               progress: bool = False, precision: str | None = None,
               graph: bool | str | None = None, pad_to: int | None = None) -> SampleResult:
        """Sample ``len(lengths)`` motions; see :func:`sample`. ``progress`` shows a tqdm bar
        over the denoising steps (on a terminal only, as tqdm decides); ``precision`` and
        ``graph`` override the sampler's (class doc). ``pad_to``: pad the batch to at least
        this many frames (a row's motion does not depend on the padding; batches padded
        alike share a recorded loop)."""
        precision = resolve_precision(precision if precision is not None else self.precision, self.device)
        graph = resolve_graph(graph if graph is not None else self.graph, self.device)
        settings = SampleSettings() if settings is None else settings
        if not isinstance(settings, SampleSettings):
            raise TypeError(f"settings must be a SampleSettings, got {type(settings).__name__}")
        texts, lengths, n, seeds = check_inputs(
            texts, lengths, keyframes, feature_dim=self.feature_dim, text_emb=text_emb,
            text_dim=int(self.model.config.text_dim), seeds=seeds, max_length=self.max_length)
        if pad_to is not None:
            if isinstance(pad_to, bool) or not isinstance(pad_to, int) or pad_to < 1:
                raise ValueError(f"pad_to must be an int >= 1, got {pad_to!r}")
            if pad_to > n:
                n = pad_to
                if keyframes is not None:
                    keyframes = keyframes.pad_frames(n)
        if text_emb is None and self.text_encoder is None:
            raise ValueError("text_encoder is required when text_emb is not given")
        if generator is not None and seeds is not None:
            raise ValueError("give either seeds or generator, not both")
        if generator is None and seeds is None:
            seeds = [int(s) for s in torch.randint(0, 2**62, (len(lengths),)).tolist()]
        if settings.mode != "diffkfc" and keyframes is None:
            raise ValueError(f"mode={settings.mode!r} needs keyframes")
        if scheduler is None:
            scheduler = self._scheduler(settings)
        if text_emb is None:
            text_emb = self.text_encoder.encode(list(texts))
        exact = (settings.tg_mode == "exact" and (settings.transition_guidance or settings.mode == "grad"))
        ctx = torch.no_grad() if exact else torch.inference_mode()
        with ctx:
            if not progress:
                return self._run(text_emb, lengths, n, keyframes, settings, seeds, generator, scheduler, exact,
                                 callback, precision, graph)
            from tqdm.auto import tqdm

            total = len(_timesteps(scheduler))
            with tqdm(total=total, desc=f"denoise[{len(lengths)}]", unit="step", leave=False, disable=None,
                      file=sys.stderr) as bar:
                def tick(i: int, n_steps: int) -> None:
                    bar.update(1)
                    if callback is not None:
                        callback(i, n_steps)

                return self._run(text_emb, lengths, n, keyframes, settings, seeds, generator, scheduler, exact, tick,
                                 precision, graph)

    # ------------------------------------------------------------------ the loop
    def _run(self, text_emb, lengths, n, keyframes, settings, seeds, generator, scheduler, exact, callback,
             precision="fp32", graph=False):
        device = self.device
        model = self._network(precision)
        denoise = self._denoiser(model)
        d = self.feature_dim
        dtype = torch.float32  # x_t, noise, guidance and scheduler maths (the network: ``precision``)
        # no autocast weight cache: it must not outlive a recorded graph's region
        amp = (torch.autocast(device.type, dtype=torch.bfloat16, cache_enabled=False) if precision == "bf16"
               else contextlib.nullcontext())
        b = len(lengths)
        len_t = torch.tensor(lengths, device=device, dtype=torch.long)
        pad = torch.arange(n, device=device)[None] < len_t[:, None]
        padded = any(length < n for length in lengths)  # known on the host: no mask when False
        text_emb = text_emb.to(device=device, dtype=torch.float32)

        from diffkfc.model.keyframes import Keyframes

        has_kf = keyframes is not None and bool(keyframes.frame_mask().any())
        if keyframes is None:
            keyframes = Keyframes.empty(b, n, d, device=device, dtype=dtype)
        keyframes = keyframes.to(device)
        fmask = keyframes.feature_mask() & pad[..., None]
        kf_values = keyframes.masked_values().to(dtype)
        no_kf = keyframes.drop(torch.ones(b, dtype=torch.bool, device=device))

        # the conditions, encoded once per sample (paper: the encoder never sees t)
        passes = G.plan_passes(settings, has_kf)
        null_text = torch.zeros_like(text_emb)
        inputs = {G.PASS_CK: (text_emb, keyframes), G.PASS_C0: (text_emb, no_kf), G.PASS_00: (null_text, no_kf)}
        with amp:  # all passes in one encoder call (its launches, not its rows, cost at small batches)
            if len(passes) == 1:
                cond = model.encode_condition(*inputs[passes[0]], pad)
            else:
                cond = model.encode_condition(torch.cat([inputs[p][0] for p in passes]),
                                              Keyframes.cat(*[inputs[p][1] for p in passes]),
                                              pad.repeat(len(passes), 1))
            if hasattr(model, "prepare_condition"):  # cross-attention K/V once per sample
                cond = model.prepare_condition(cond, padded=padded)
        k = len(passes)

        # guidance targets (their value checks run here, once: the loop reads nothing back)
        tg_on = settings.transition_guidance and has_kf
        key_idx = key_val = None
        if tg_on:
            key_idx, key_val = G.keyframe_targets(fmask, kf_values, bucket=bool(graph))
            tg_on = key_idx.shape[1] > 0
        grad_on = settings.mode == "grad" and has_kf and settings.grad_scale > 0
        inpaint = settings.mode == "inpaint" and has_kf
        world = None
        if (settings.world_guidance and has_kf and keyframes.has_placement and self.skeleton
                and self.mean is not None and self.std is not None):
            world = G.WorldTargets(keyframes, self.mean, self.std, self.skeleton, pad=pad,
                                   smooth=settings.kf_guidance_smooth, bucket=bool(graph))
            world = world if world.active else None

        correct = self._world_correction(world, settings.kf_guidance_iters, (b, n, d))
        timesteps = _timesteps(scheduler)
        acp = _alphas_cumprod(scheduler).tolist()  # host floats: the loop reads no tensor
        t_steps = t_emb = None
        if hasattr(model, "embed_timesteps"):  # every step's time token in one call, before the loop
            t_steps = torch.tensor(timesteps, device=device, dtype=torch.long)
            with amp:
                t_emb = model.embed_timesteps(t_steps)
        active = G.guided_step_indices(len(timesteps), settings.tg_steps)
        world_active = G.guided_step_indices(len(timesteps), settings.kf_guidance_steps)
        stochastic = settings.sampler == "ddpm" or settings.eta > 0
        keys = None
        if generator is None:
            from .noise import seed_keys

            keys = seed_keys(seeds, device)
        state = {"cond": cond, "pad": pad, "pad_k": (pad.repeat(k, 1) if k > 1 else pad) if padded else None,
                 "noise_pad": pad[..., None] if padded else None, "len_t": len_t, "keys": keys,
                 "fmask": fmask if inpaint or grad_on else None, "kf_values": kf_values if inpaint or grad_on else None,
                 "key_idx": key_idx, "key_val": key_val, "world": world, "t_steps": t_steps, "t_emb": t_emb}
        history = [] if settings.return_history else None
        if inpaint:  # q_sample's host coefficient tables are built on first use: now, not in the loop
            scheduler.add_noise(kf_values[:1], kf_values[:1], timesteps[0])

        def loop(st: dict, n_steps: int | None = None, callback=None, history=None) -> torch.Tensor:
            """Every denoising step; reads its inputs from ``st`` only, and nothing back to the host."""
            noise = _Noise(n=n, d=d, dtype=dtype, keys=st["keys"], pad=st["noise_pad"], generator=generator,
                           batch=b, device=device)
            cond_s, pad_s, pad_k, len_s = st["cond"], st["pad"], st["pad_k"], st["len_t"]
            fmask_s, kf_s, world_s = st["fmask"], st["kf_values"], st["world"]
            tsteps_s, temb_s = st["t_steps"], st["t_emb"]

            def predict(x: torch.Tensor, t: int, i: int) -> torch.Tensor:
                x_in = x.repeat(k, 1, 1) if k > 1 else x
                with amp:
                    if temb_s is None:
                        out = denoise(x_in, torch.full((k * b,), t, dtype=torch.long, device=device), cond_s, pad_k)
                    else:  # views of step i's rows: no kernel
                        out = denoise(x_in, tsteps_s[i].expand(k * b), cond_s, pad_k,
                                      t_emb=temb_s[i].expand(k * b, -1))
                out = out.to(dtype)
                if k == 1:
                    return out
                return G.combine(dict(zip(passes, out.chunk(k))), settings)

            def x0_grad(x0):
                if tg_on:
                    return G.transition_loss(x0.detach(), st["key_idx"], st["key_val"], len_s, settings)[1]
                return G.reconstruction_loss(x0.detach(), fmask_s, kf_s)[1]

            x = noise.draw()  # x_T ~ N(0, I)
            steps = timesteps if n_steps is None else timesteps[:n_steps]
            for i, t in enumerate(steps):
                t_prev = timesteps[i + 1] if i + 1 < len(timesteps) else -1
                if inpaint:  # MDM-inp: impose q(x_t | x0 = kf) on the keyframe entries
                    z = noise.draw()
                    x = torch.where(fmask_s, scheduler.add_noise(kf_s, z, t), x)  # q_sample (host floats)
                guide = (tg_on or grad_on) and active[i]
                var = G.step_variance(acp, t, t_prev)
                mean_shift = None
                scale_x0 = settings.tg_scale if tg_on else settings.grad_scale
                if guide and var > 0 and exact:
                    with torch.enable_grad():
                        x_in = x.detach().requires_grad_(True)
                        x0 = predict(x_in, t, i)
                        g_x0 = x0_grad(x0)
                        (g_xt,) = torch.autograd.grad(x0, x_in, grad_outputs=g_x0.to(x0.dtype))
                    x0 = x0.detach()
                    mean_shift = (-scale_x0 * var) * g_xt  # Eq. 5, descending ∇_{x_t} L
                else:
                    x0 = predict(x, t, i)
                if world_s is not None:  # world-space keyframe guidance on x̂0, then the final refinement
                    if world_active[i]:
                        x0 = G.world_keyframe_step(x0, world_s, scale=settings.kf_guidance,
                                                   iters=settings.kf_guidance_iters, correction=correct)
                    if t_prev < 0:
                        x0 = G.world_keyframe_step(x0, world_s, scale=1.0, iters=settings.kf_guidance_iters,
                                                   outer=settings.kf_refine_iters, correction=correct)
                if guide and var > 0 and not exact:
                    # Eq. 5 with ∇_{x_t} L ≈ √ᾱ_t · ∇_{x̂0} L (G.x0_to_xt_coef)
                    mean_shift = (-scale_x0 * var * G.x0_to_xt_coef(acp, t)) * x0_grad(x0)
                if mean_shift is not None and padded:  # (all frames real: nothing to mask)
                    mean_shift = mean_shift * pad_s[..., None]
                if history is not None:
                    history.append(x0.detach().to("cpu", torch.float32).clone())
                # each row's own draw (zeros at the last step, whose variance is 0)
                step_noise = (noise.draw() if t_prev >= 0 else torch.zeros_like(x)) if stochastic else None
                out = scheduler.step(x0, t, x, mean_shift=mean_shift, noise=step_noise)
                x = out.prev_sample
                if padded:
                    x = x * pad_s[..., None]
                if callback is not None:
                    callback(i, len(timesteps))
            return x

        from diffkfc.ops.checks import trusted_values

        with trusted_values():  # key_idx / lengths were built and checked above
            if graph and generator is None and not exact and history is None:
                key = (id(model), getattr(self, "_bf16_generation", 0), self.compile, precision, settings,
                       tuple(passes), b, n, d, padded, tg_on, grad_on, inpaint, type(scheduler).__name__,
                       tuple(timesteps), tuple(float(acp[t]) for t in timesteps))
                record = True
                if graph == "auto":  # record a signature the second time it comes
                    seen = self.__dict__.setdefault("_graph_seen", OrderedDict())
                    record = seen.get(key) is True  # False: its recording failed once
                    seen.setdefault(key, True)
                    seen.move_to_end(key)
                    while len(seen) > 256:
                        seen.popitem(last=False)
                x = None
                if record:
                    try:
                        x = self._loop_graphs("cuda" if graph == "auto" else graph).run(
                            key, state, loop, warmup=lambda st: loop(st, n_steps=1))
                    except (RuntimeError, torch.cuda.OutOfMemoryError) as exc:
                        if graph != "auto":  # asked for explicitly: say so
                            raise
                        self._graph_seen[key] = False  # the automatic choice falls back, once per signature
                        _warn_once(f"diffkfc: recording the sampling loop as a CUDA graph failed "
                                   f"({type(exc).__name__}: {str(exc).splitlines()[0][:200]}); this batch shape "
                                   "samples eagerly (DIFFKFC_CUDA_GRAPH=0 turns recording off)")
                        if torch.cuda.is_available():
                            torch.cuda.synchronize()
                    if x is not None and callback is not None:
                        for i in range(len(timesteps)):
                            callback(i, len(timesteps))
                if x is None:
                    x = loop(state, callback=callback)
            else:
                x = loop(state, callback=callback, history=history)
        if inpaint or settings.paste_keyframes:
            x = torch.where(fmask, kf_values, x)
        x = x * pad[..., None]
        raw = None
        if self.mean is not None and self.std is not None:
            raw = (x * self.std.to(device, x.dtype) + self.mean.to(device, x.dtype)) * pad[..., None]
        return SampleResult(features=x, features_raw=raw, lengths=len_t, history=history, timesteps=timesteps)

    def _scheduler(self, settings: SampleSettings):
        """The scheduler of ``settings``, made once per (sampler, eta, steps) and kept: building
        the 1,000-step tables took ~1 ms of host time per call (its step is stateless)."""
        key = (settings.sampler, float(settings.eta), settings.num_steps_or_default, id(self.schedule))
        cache = self.__dict__.setdefault("_schedulers", OrderedDict())
        sched = cache.get(key)
        if sched is None:
            sched = cache[key] = make_scheduler(settings, self.schedule)
            while len(cache) > 16:
                cache.popitem(last=False)
        cache.move_to_end(key)
        return sched

    def _network(self, precision: str) -> torch.nn.Module:
        """The module that runs: the model, or for ``"bf16-true"`` its bf16 copy (remade
        whenever a parameter or buffer of the model changed since the copy was made)."""
        if precision != "bf16-true":
            return self.model
        tensors = [*self.model.parameters(), *self.model.buffers()]
        # (inference tensors, e.g. a model built under inference_mode, have no version
        # counter: they cannot be changed in place outside inference mode either)
        stamp = tuple((t.data_ptr(), -1 if t.is_inference() else t._version, t.dtype) for t in tensors)
        cached = getattr(self, "_bf16", None)
        if cached is None or cached[0] != stamp:
            import copy

            net = copy.deepcopy(self.model).to(torch.bfloat16).eval().requires_grad_(False)
            if cached is not None:  # the old copy's compiled denoiser goes with it
                getattr(self, "_compiled", {}).pop(id(cached[1]), None)
            self._bf16_generation = getattr(self, "_bf16_generation", 0) + 1
            self._bf16 = cached = (stamp, net)
        return cached[1]

    def _denoiser(self, model: torch.nn.Module) -> Callable:
        """``model.denoise``, through ``torch.compile`` when the sampler compiles (one
        compiled function per module, kept)."""
        if not self.compile:
            return model.denoise
        compiled = getattr(self, "_compiled", None)
        if compiled is None:
            compiled = self._compiled = {}
        if id(model) not in compiled:
            compiled[id(model)] = (model, torch.compile(model.denoise, **self._compile_kwargs()))
        return compiled[id(model)][1]

    def _compile_kwargs(self) -> dict:
        backend = "inductor" if self.compile is True else self.compile
        kwargs = {"backend": backend}
        if backend == "inductor":
            mode = os.environ.get("DIFFKFC_COMPILE_MODE") or None
            if mode not in COMPILE_MODES:
                raise ValueError(f"DIFFKFC_COMPILE_MODE must be one of {COMPILE_MODES[1:]}, got {mode!r} "
                                 "(modes with CUDA graphs would nest in the recorded loop)")
            kwargs["mode"] = mode
        return kwargs

    def _world_correction(self, world, iters: int, shape: tuple) -> Callable | None:
        """:func:`~diffkfc.sampling.guidance.world_correction` through ``torch.compile`` when
        the sampler compiles (one compiled function, kept): at batch 1 a Gauss–Newton step
        is ~650 small kernels eagerly. Each new shape is compiled here, on zeros, before the
        loop (never inside a graph capture); as for the denoiser, a second shape makes
        dynamo compile a graph with dynamic sizes. A compiler failure warns once; the guidance
        then runs eagerly. ``None``: eager."""
        if not self.compile or world is None or iters <= 0 or getattr(self, "_world_compiled", None) is False:
            return None
        if getattr(self, "_world_compiled", None) is None:
            self._world_compiled = torch.compile(G.world_correction, **self._compile_kwargs())
            self._world_seen = set()
        key = (shape, tuple(world.idx.shape), world.kernel is None, int(iters), world.pad.device)
        if key not in self._world_seen:
            try:
                with torch.no_grad():  # as world_keyframe_step calls it (dynamo guards on the grad mode)
                    self._world_compiled(torch.zeros(shape, dtype=G.GUIDANCE_DTYPE, device=world.pad.device),
                                         world, int(iters))
            except Exception as exc:  # noqa: BLE001 — any compiler failure: eager guidance, said once
                self._world_compiled = False
                _warn_once(f"diffkfc: compiling the world-space keyframe guidance failed "
                           f"({type(exc).__name__}: {str(exc).splitlines()[0][:200] if str(exc) else ''}); "
                           "it runs eagerly")
                return None
            self._world_seen.add(key)
        return self._world_compiled

    def _loop_graphs(self, backend):
        from .graph import LoopGraphs

        backend = "cuda" if backend is True else backend
        graphs = getattr(self, "_graphs", None)
        if graphs is None or graphs.backend != backend:
            graphs = self._graphs = LoopGraphs(backend)
        return graphs


_WARNED: set[str] = set()


def _warn_once(message: str) -> None:
    if message not in _WARNED:
        _WARNED.add(message)
        print(message, file=sys.stderr)


def _text_encoder_name(cfg: dict, model) -> str:
    te = cfg.get("text_encoder")
    if isinstance(te, dict):
        te = te.get("name")
    return str(te or model.config.text_encoder)


def sample(model: torch.nn.Module, texts: Sequence[str] | None, lengths, *, keyframes=None,
           settings: SampleSettings | None = None, text_encoder=None, text_emb: torch.Tensor | None = None,
           generator: torch.Generator | None = None, seed: int | Sequence[int] | None = None,
           device: str | torch.device | None = None, schedule=None, mean=None, std=None,
           scheduler=None, precision: str | None = None) -> SampleResult:
    """Sample motions from text (+ keyframes) with ``model`` (a ``DiffKFC``).

    Args:
        model: the denoiser (``encode_condition`` / ``denoise``); put in eval mode.
        texts: one description per motion (non-empty), or ``None`` with ``text_emb``.
        lengths: frames per motion (ints >= 1); motions are padded to the longest (or to
            the keyframes' ``N``).
        keyframes: ``Keyframes`` ``[B, N, D]`` (normalised features), per-frame or
            per-feature mask (body-part editing), or ``None`` (text only).
        settings: :class:`SampleSettings` (sampler, steps, guidance, mode, ...).
        text_encoder / text_emb: how texts become ``[B, E]`` embeddings.
        generator: one generator for the whole batch, or ``seed``: an int (row ``b`` uses
            ``seed + b``) or one int per row (each row its own generator; a row's result
            does not depend on its batch).
        device: move the model there first (default: where the model is).
        schedule / scheduler: a ``NoiseSchedule`` (default 1000 cosine steps) or a ready
            scheduler with its timesteps set.
        mean, std: ``[D]`` statistics; when given, ``features_raw`` is de-normalised.
        precision: ``"bf16"`` (the network under bf16 autocast; ``x_t`` and the scheduler
            in float32), ``"bf16-true"`` (bf16 weights), ``"fp32"``, or ``None``: bf16-true on
            CUDA, fp32 elsewhere.

    Returns:
        :class:`SampleResult`. Raises ``ValueError``/``TypeError`` naming the bad argument
        before any work starts.
    """
    if device is not None:
        model = model.to(device)
    model.eval()
    sampler = Sampler(model, schedule=schedule, text_encoder=text_encoder, mean=mean, std=std)
    return sampler.sample(texts, lengths, keyframes=keyframes, settings=settings, text_emb=text_emb,
                          seeds=seed, generator=generator, scheduler=scheduler, precision=precision)
