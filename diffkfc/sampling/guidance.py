"""Guidance at sampling time: classifier-free passes, transition guidance, MDM-grad.

Classifier-free guidance (paper "Classifier-free Guidance", extended with a text scale).
With ``C`` the text, ``kf`` the keyframes and ``∅`` a dropped condition::

    x0 = x0(∅,∅) + g·(x0(C,∅) − x0(∅,∅)) + s·(x0(C,kf) − x0(C,∅))

``g = 1`` gives the paper's ``x0(C,∅) + s·(x0(C,kf) − x0(C,∅))``; ``s = g = 1`` gives the
conditional model ``x0(C,kf)`` and then only that pass runs. The passes a setting needs
(:func:`plan_passes`) are stacked along the batch and run in ONE ``denoise`` call per step.

Transition guidance (paper Eq. 4–5). Eq. 5 is written ``μ̂ = μ + r·Σ·∇L``; ``L`` (Eq. 4)
is a loss to be *lowered*, so we step against its gradient::

    mean_shift = −r · Σ_t · ∇_{x_t} L(x̂0)

``tg_mode="exact"``: ``∇_{x_t} L`` by autograd through the denoiser (and the guidance
combination). ``tg_mode="x0"``: no backprop through the network; the gradient of ``L``
on the predicted ``x̂0`` is carried to the mean through the scheduler's own ``x̂0``
coefficient, ``mean_shift = −r · Σ_t · (∂μ/∂x̂0) · ∇_{x̂0} L`` (the shift of μ that moving
``x̂0`` by ``−r·Σ_t·∇L`` would cause). ``∂μ/∂x̂0`` is :func:`x0_mean_coef`: for DDPM the
posterior coefficient ``β_t √ᾱ_{t−1} / (1 − ᾱ_t)``; for DDIM
``√ᾱ_prev − √(1 − ᾱ_prev − σ²) · √(ᾱ_t / (1 − ᾱ_t))``. ``Σ_t`` is the scheduler's step
variance (for DDIM with ``eta = 0``, the DDPM posterior variance of the respaced step), so
at the last step (``Σ = 0``) nothing moves. Only whole keyframe frames enter Eq. 4 (a
per-feature mask, as in body-part editing, has no transitions to smooth).

MDM-grad (Table 2): the same shift with the keyframe reconstruction error
``Σ_{given entries} (x̂0 − kf)² / #given`` in place of ``L`` and ``grad_scale`` in place
of ``r``, always in the ``x0`` form, with the network run without keyframes.
"""
from __future__ import annotations

import math
from typing import NamedTuple, Sequence

import torch

from .. import ops
from .settings import SampleSettings

__all__ = ["PASS_CK", "PASS_C0", "PASS_00", "plan_passes", "combine", "keyframe_targets",
           "transition_loss", "reconstruction_loss", "x0_mean_coef", "step_variance", "WorldTargets",
           "world_keyframe_step", "x0_to_xt_coef", "bucket_size"]

PASS_CK, PASS_C0, PASS_00 = "C,kf", "C,0", "0,0"


def plan_passes(settings: SampleSettings, has_keyframes: bool) -> tuple[str, ...]:
    """The conditions the guided prediction needs, conditional first.

    In ``inpaint``/``grad`` mode, and without keyframes, the model never sees keyframes, so
    ``x0(C,kf) = x0(C,∅)`` and ``s`` has no effect.
    """
    use_kf = has_keyframes and settings.mode == "diffkfc"
    passes = [PASS_CK if use_kf else PASS_C0]
    if use_kf and (settings.kf_scale != 1.0 or settings.text_scale != 1.0):
        passes.append(PASS_C0)
    if settings.text_scale != 1.0:
        passes.append(PASS_00)
    return tuple(passes)


def combine(preds: dict[str, torch.Tensor], settings: SampleSettings) -> torch.Tensor:
    """The guided ``x0`` from the per-condition predictions (formula in the module doc)."""
    s, g = float(settings.kf_scale), float(settings.text_scale)
    # each term a + w·(b − a) is one lerp kernel (at batch 1 a step is made of small kernels)
    if PASS_00 not in preds:
        if PASS_CK in preds and PASS_C0 in preds:
            return torch.lerp(preds[PASS_C0], preds[PASS_CK], s)
        return preds[PASS_C0] if PASS_C0 in preds else preds[PASS_CK]
    base = torch.lerp(preds[PASS_00], preds[PASS_C0], g)
    if PASS_CK in preds:
        return torch.add(base, preds[PASS_CK] - preds[PASS_C0], alpha=s)
    return base


def bucket_size(k: int) -> int:
    """``k`` rounded up to a power of two (0 stays 0): target counts that share a recorded loop."""
    return 0 if k <= 0 else 1 << (int(k) - 1).bit_length()


def keyframe_targets(feature_mask: torch.Tensor, values: torch.Tensor,
                     bucket: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
    """Whole keyframe frames as ``(key_idx [B, K] (-1 none), key_val [B, K, D])`` for Eq. 4.

    ``bucket``: ``K`` rounded up to :func:`bucket_size` (the extra slots are ``-1``: the
    loss is the same), so batches with similar keyframe counts share one recorded loop."""
    full = feature_mask.all(-1)
    b, n = full.shape
    k = int(full.sum(-1).max()) if full.numel() else 0
    if bucket:
        k = min(bucket_size(k), n)
    pos = torch.arange(n, device=full.device).expand(b, n)
    idx = torch.where(full, pos, torch.full_like(pos, n)).sort(-1).values[:, :k]
    ok = idx < n
    safe = torch.where(ok, idx, torch.zeros_like(idx))
    val = torch.gather(values, 1, safe[..., None].expand(b, k, values.shape[-1]))
    val = torch.where(ok[..., None], val, torch.zeros((), dtype=val.dtype, device=val.device))
    return torch.where(ok, idx, torch.full_like(idx, -1)), val


def transition_loss(x0: torch.Tensor, key_idx: torch.Tensor, key_val: torch.Tensor, lengths: torch.Tensor,
                    settings: SampleSettings) -> tuple[torch.Tensor, torch.Tensor]:
    """Eq. 4 per row ``[B]`` and its gradient on ``x0`` (``ops.dct_smoothness``)."""
    return ops.dct_smoothness(x0, key_idx, key_val.to(x0.dtype), settings.half_window, settings.n_basis, lengths)


def reconstruction_loss(x0: torch.Tensor, feature_mask: torch.Tensor, values: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """MDM-grad's keyframe error ``Σ_given (x0 − kf)² / #given`` per row and its gradient on x0."""
    m = feature_mask.to(x0.dtype)
    count = m.flatten(1).sum(-1).clamp_min(1.0)
    diff = (x0 - torch.where(feature_mask, values.to(x0.dtype), x0)) * m
    loss = diff.pow(2).flatten(1).sum(-1) / count
    grad = 2.0 * diff / count[:, None, None]
    return loss, grad


def _acp(alphas_cumprod: torch.Tensor, t: int) -> float:
    return 1.0 if t < 0 else float(alphas_cumprod[t])


def step_variance(alphas_cumprod: torch.Tensor, t: int, t_prev: int) -> float:
    """``Σ`` of Eq. 5 for the step ``t → t_prev``: the DDPM posterior variance of that step,
    ``(1 − ᾱ_prev) / (1 − ᾱ_t) · (1 − ᾱ_t / ᾱ_prev)`` (0 at the last step)."""
    a_t, a_p = _acp(alphas_cumprod, t), _acp(alphas_cumprod, t_prev)
    return (1.0 - a_p) / (1.0 - a_t) * (1.0 - a_t / a_p)


def x0_mean_coef(alphas_cumprod: torch.Tensor, t: int, t_prev: int, sampler: str, eta: float = 0.0) -> float:
    """``∂μ/∂x̂0`` of the step ``t → t_prev`` (μ is affine in x̂0 for both samplers)."""
    a_t, a_p = _acp(alphas_cumprod, t), _acp(alphas_cumprod, t_prev)
    if sampler == "ddpm":
        beta = 1.0 - a_t / a_p
        return math.sqrt(a_p) * beta / (1.0 - a_t)
    sigma2 = eta ** 2 * step_variance(alphas_cumprod, t, t_prev)
    return math.sqrt(a_p) - math.sqrt(max(1.0 - a_p - sigma2, 0.0)) * math.sqrt(a_t / (1.0 - a_t))


def guided_step_indices(n_steps: int, tg_steps: int | None) -> Sequence[bool]:
    """Per step index (0 = first, noisiest): whether transition guidance acts there."""
    k = n_steps if tg_steps is None else min(tg_steps, n_steps)
    return [i >= n_steps - k for i in range(n_steps)]


# ----------------------------------------------------------------------------- world space


class WorldConstants(NamedTuple):
    """The targets' tensors that :class:`~diffkfc.sampling.world_linear.WorldLinearization`
    reads, in its dtype: the feature ``std`` and ``mean`` ``[D]``, ``root_xz`` ``[3, 3]``
    (``(a, o_x, o_z) -> (o_x, 0, o_z)``), the residual's per-joint ``weight`` times ``ok``
    ``[B, K, J, 1]``, the target ``joints`` ``[B, K, J, 3]``, the rotations' ``signs`` ``[6, 3]``,
    ``std_sq`` ``[D]``, ``pad`` ``[B, N]`` (1 on real frames), ``neg_std_pad`` ``[B, N, C]``
    (``−std · pad`` on the residual's ``C`` feature channels: the correction's scale) and
    ``eye``, the identity of size ``max(K, 3)`` (unit vectors the normal matrix is made with)."""

    std: torch.Tensor
    mean: torch.Tensor
    root_xz: torch.Tensor
    weight: torch.Tensor
    joints: torch.Tensor
    signs: torch.Tensor
    std_sq: torch.Tensor
    pad: torch.Tensor
    neg_std_pad: torch.Tensor
    eye: torch.Tensor


class WorldTargets:
    """Where the placed keyframes put the body: the world-space keyframe guidance targets.

    Attributes:
        idx: int64 ``[B, K]`` frames of the placed keyframes (``0`` where ``ok`` is False).
        joints: ``[B, K, J, 3]`` target world joints (:func:`diffkfc.data.placed_positions`
            of the keyframe pose at its placement), metres.
        ok: bool ``[B, K]``.
        mean, std: ``[D]`` feature statistics (the sampler works on normalised features).
        skeleton: the skeleton name.
    """

    def __init__(self, keyframes, mean: torch.Tensor, std: torch.Tensor, skeleton, *,
                 pad: torch.Tensor | None = None, smooth: float = 0.0, bucket: bool = False) -> None:
        # built outside inference mode (its tensors enter the autograd of every guided step)
        with torch.inference_mode(False):
            self._build(keyframes, mean.clone(), std.clone(), skeleton, bucket)
            b, n = keyframes.values.shape[:2]
            dev = keyframes.values.device
            self.pad = (torch.ones(b, n, dtype=torch.bool, device=dev) if pad is None else pad.to(dev).clone())
            self.kernel = _gaussian_kernel(smooth, dev)
            self._constants = self._constants_of(GUIDANCE_DTYPE)  # the guidance's dtype: once, not per correction

    def smooth(self, v: torch.Tensor) -> torch.Tensor:
        """A correction ``[B, N, D]`` blurred over time (Gaussian, ``smooth`` frames) within
        each row's real frames (``P S P v``)."""
        if self.kernel is None:
            return v * self.pad[..., None]
        m = self.pad[..., None].to(v.dtype)
        d = v.shape[-1]
        k = self.kernel.to(v.dtype)
        vm = v * m
        y = torch.nn.functional.conv1d(vm.transpose(1, 2), k.expand(d, 1, -1), padding=k.shape[-1] // 2, groups=d)
        y = y.transpose(1, 2)
        return y * m

    def _build(self, keyframes, mean: torch.Tensor, std: torch.Tensor, skeleton, bucket: bool = False) -> None:
        from diffkfc.data.features import placed_positions

        placed = (keyframes.placed_mask() & keyframes.frame_mask()).clone()
        b, n = placed.shape
        k = int(placed.sum(-1).max()) if placed.numel() else 0  # once, before the loop
        if bucket:  # extra slots are not ok: zero residual, the same solve
            k = min(bucket_size(k), n)
        pos = torch.arange(n, device=placed.device).expand(b, n)
        idx = torch.where(placed, pos, torch.full_like(pos, n)).sort(-1).values[:, :k]
        self.ok = idx < n
        self.idx = torch.where(self.ok, idx, torch.zeros_like(idx))
        self.mean = mean.to(placed.device, torch.float32)
        self.std = std.to(placed.device, torch.float32)
        self.skeleton = skeleton
        raw = keyframes.values.float().clone() * self.std + self.mean
        gather = lambda t: torch.gather(t, 1, self.idx[..., None].expand(b, k, t.shape[-1]))  # noqa: E731
        place = keyframes.placement_or_zeros().float().clone()
        self.joints = placed_positions(gather(raw), gather(place), skeleton)
        self.count = self.ok.sum(-1)
        # the residual's per-joint weight (root √(J − 1)), built here: the loop may be a
        # recorded CUDA graph, where writing a host scalar into a device tensor is a copy
        j = self.joints.shape[2]
        self.joint_w = torch.ones(j, dtype=torch.float32, device=placed.device)
        self.joint_w[0] = math.sqrt(max(j - 1, 1))
        # (heading, root x, root z) -> (root x, 0, root z), for world_linear's J v
        self.root_xz = torch.tensor([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]], device=placed.device)
        # world_linear's sign vectors, so that its rotations are products, not stacks of slices
        # (s = sin 2a, c = cos 2a): R's (−s, s) on (x, z) pairs, ∂/∂a's (−2, 2), then on (x, y, z)
        # (c, 1, c) = c·(1, 0, 1) + (0, 1, 0), (−s, 0, s) and ∂/∂a's (−2, 0, 2)
        self.signs = torch.tensor([[-1.0, 1.0, 0.0], [-2.0, 2.0, 0.0], [1.0, 0.0, 1.0], [0.0, 1.0, 0.0],
                                   [-1.0, 0.0, 1.0], [-2.0, 0.0, 2.0]], device=placed.device)
        # world_linear's sums over frames as 0/1 matrices (float64, the guidance's dtype):
        # t < f ([N, N]); t <= idx_k and t == idx_k per used keyframe slot ([B, K, N])
        frames = torch.arange(n, device=placed.device)
        self.earlier = (frames[:, None] < frames[None, :]).to(torch.float64)
        used = self.ok[..., None]
        self.reach = ((frames <= self.idx[..., None]) & used).to(torch.float64)
        self.hit = ((frames == self.idx[..., None]) & used).to(torch.float64)

    def _constants_of(self, dtype: torch.dtype) -> "WorldConstants":
        weight = (self.ok[..., None].to(dtype) * self.joint_w.to(dtype))[..., None]  # [B, K, J, 1]
        std, pad = self.std.to(dtype), self.pad.to(dtype)
        k, j = self.joints.shape[1:3]
        c = 4 + 3 * (j - 1)  # the residual's feature channels
        eye = torch.eye(max(k, 3), dtype=dtype, device=pad.device)
        return WorldConstants(std, self.mean.to(dtype), self.root_xz.to(dtype), weight, self.joints.to(dtype),
                              self.signs.to(dtype), std.square(), pad, -std[:c] * pad[..., None], eye)

    def constants(self, dtype: torch.dtype) -> "WorldConstants":
        """:class:`WorldConstants` in ``dtype`` for
        :class:`~diffkfc.sampling.world_linear.WorldLinearization`, made with the targets for
        the guidance's float64 (in a recorded loop each would otherwise be a kernel per correction)."""
        return self._constants if dtype == GUIDANCE_DTYPE else self._constants_of(dtype)

    @property
    def active(self) -> bool:
        return self.idx.shape[1] > 0

    def _offsets(self, x0: torch.Tensor) -> torch.Tensor:
        from diffkfc.data.features import features_to_positions

        joints = features_to_positions(x0 * self.std.to(x0.dtype) + self.mean.to(x0.dtype), self.skeleton)
        b, k = self.idx.shape
        at = torch.gather(joints, 1, self.idx[:, :, None, None].expand(b, k, *joints.shape[2:]))
        return (at - self.joints.to(at.dtype)) * self.ok[..., None, None]

    def residual(self, x0: torch.Tensor) -> torch.Tensor:
        """``[B, K, J, 3]``: world joints of ``x0`` (normalised ``[B, N, D]``) at the placed
        keyframes minus the targets (0 where no keyframe), the root's row weighted by
        ``√(J − 1)``: the facing-frame joint features can move every other joint at once,
        so with equal weights a wrong root position (pelvis off the body) would cost only
        ``1/J`` of the error; weighted, the root counts as much as the rest together."""
        r = self._offsets(x0)
        return r * self.joint_w.to(r.dtype)[:, None]

    def error(self, x0: torch.Tensor) -> torch.Tensor:
        """``[B]`` mean joint distance (m) at the placed keyframes (0 for rows without any)."""
        dist = self._offsets(x0).norm(dim=-1).mean(-1)  # [B, K]
        return dist.sum(-1) / self.count.clamp_min(1)


GUIDANCE_DTYPE = torch.float64


def _gaussian_kernel(sigma: float, device) -> torch.Tensor | None:
    if sigma <= 0:
        return None
    half = max(1, int(math.ceil(3 * sigma)))
    t = torch.arange(-half, half + 1, dtype=torch.float64, device=device)
    k = torch.exp(-0.5 * (t / sigma) ** 2)
    return (k / k.sum())[None, None]


# CG stops on a row once its normal-equation residual falls below CG_TOL of the first one.
CG_TOL = 1e-10


def world_keyframe_step(x0: torch.Tensor, targets: WorldTargets, *, scale: float, iters: int,
                        outer: int = 1, correction=None) -> torch.Tensor:
    """World-space keyframe guidance on the predicted ``x0`` (GMD / OmniControl style).

    ``L(x0) = ‖r(x0)‖²`` with ``r`` the world joints of ``x0`` at the placed keyframes
    minus their targets (:meth:`WorldTargets.residual`, through the differentiable root
    integration of :func:`diffkfc.data.features_to_positions`). Plain gradient steps on
    ``L`` converge slowly — a keyframe's joints depend on its own pose features (large
    effect) and on the root velocity of every earlier frame (small effect each) — so each
    of the ``outer`` steps is a Gauss–Newton step: ``iters``
    conjugate-gradient iterations (CGLS, per row, started at 0: the smallest correction in
    the normalised-feature metric, spread evenly over the frames before each keyframe) on
    the linearised problem ``min_δ ‖r + J δ‖²``, with ``J δ`` and ``Jᵀ r`` in closed form
    (:mod:`diffkfc.sampling.world_linear`: the derivative of the decoder's root
    integration, on the residual's feature channels only; the same map as autograd's to
    float rounding, ~10× fewer kernels); the correction is then blurred over time
    (:meth:`WorldTargets.smooth`, ``smooth`` frames), so a keyframe is reached by a smooth
    bump rather than a jump at one frame, and the next step re-linearises and corrects
    what the blur left. (Solving through the blur instead, ``min ‖r + J S u‖²``, is
    ill-conditioned: it amplified float rounding of the input to 1e-1 of the features.)
    then ``x0 ← x0 + scale · δ`` (``scale = 1``: the whole linearised correction). The
    step needs no tuning to the data's units, is the same for DDPM and DDIM, and runs on
    the device with no host read, in float64: CG amplifies rounding, and in float32 the
    summation order of a padded batch would make a row's motion depend on its batch.
    ``correction``: :func:`world_correction` or a compiled version of it (the sampler's
    ``compile``).
    """
    if not targets.active or iters <= 0 or scale <= 0 or outer <= 0:
        return x0
    correct = world_correction if correction is None else correction
    with torch.no_grad():
        x = x0.detach().to(GUIDANCE_DTYPE)
        for _ in range(int(outer)):
            x = x + float(scale) * correct(x, targets, int(iters))
    return x.to(x0.dtype)


def world_correction(x: torch.Tensor, targets: WorldTargets, iters: int) -> torch.Tensor:
    """One Gauss–Newton correction of :func:`world_keyframe_step` (``iters >= 1`` CG
    iterations, then the blur): ``[B, N, D]`` in ``x``'s dtype (float64), 0 on padding.

    CGLS on ``min_δ ‖r + J P δ‖²`` from ``δ = 0``, run in the residual space: every search
    direction is ``p = −P Jᵀ y`` for a ``[B, K, J, 3]`` vector ``y``, so ``J p = −A y``
    with ``A = J P Jᵀ`` (:meth:`~diffkfc.sampling.world_linear.WorldLinearization.normal_map`,
    made once, on ``[B, K, ·]`` tensors), ``‖P Jᵀ r‖² = rᵀ A r``, and ``A p``'s update
    ``A y ← A r + β A y`` needs no second product. The same iterates as CGLS with ``J v`` and
    ``Jᵀ g`` over every frame in each iteration (to float rounding; ``test_world_linear.py``),
    one ``A`` product per iteration and one ``Jᵀ`` at the end."""
    from .world_linear import WorldLinearization

    lin = WorldLinearization(targets, x)               # J v, Jᵀ g in closed form, on the residual's channels
    normal = lin.normal_map()                          # y -> J P Jᵀ y
    res = lin.residual                                 # residual of the linear model
    y_dir, a_dir = res, normal(res)                    # p = −P Jᵀ y_dir, J p = −a_dir
    gamma = _dot(res, a_dir)                           # ‖P Jᵀ r‖²
    tol = CG_TOL * gamma
    y_delta = None
    for i in range(int(iters)):
        den = _dot(a_dir, a_dir)                       # ‖J p‖²
        # converged rows stop (CG on round-off would take O(1) steps in noise directions):
        # α = 0 where γ <= tol, and where ‖J p‖² = 0 (γ / 0 is inf or nan, made 0)
        alpha = torch.nan_to_num(torch.where(gamma > tol, gamma, 0.0) / den, nan=0.0, posinf=0.0)
        y_delta = alpha * y_dir if y_delta is None else torch.addcmul(y_delta, alpha, y_dir)
        if i == int(iters) - 1:
            break
        res = torch.addcmul(res, alpha, a_dir, value=-1.0)  # r + α J p
        a_res = normal(res)
        g_new = _dot(res, a_res)
        # a stopped row keeps its residual (α = 0), so its γ stays <= tol and α stays 0;
        # β = 0 where γ = 0 (rows without keyframes: 0 / 0)
        beta = torch.nan_to_num(g_new / gamma, nan=0.0, posinf=0.0)
        y_dir, a_dir = torch.addcmul(res, beta, y_dir), torch.addcmul(a_res, beta, a_dir)
        gamma = g_new
    delta = lin.vjp(y_delta, lin.neg_std_pad)          # δ = −P Jᵀ y_δ (real frames only)
    return lin.pad_channels(targets.smooth(delta))


def _dot(u: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Per-row dot products of ``[B, ...]`` tensors as ``[B, 1, 1, 1]`` (one batched product)."""
    b = u.shape[0]
    return (u.reshape(b, 1, -1) @ v.reshape(b, -1, 1)).view(b, 1, 1, 1)


def x0_to_xt_coef(alphas_cumprod: torch.Tensor, t: int) -> float:
    """``∂x̂0/∂x_t ≈ √ᾱ_t`` (exact for unit-Gaussian data — normalised features — whose
    optimal denoiser is ``x̂0 = √ᾱ_t x_t``): turns a gradient on ``x̂0`` into the
    ``∇_{x_t} L`` of Eq. 5 in transition guidance's ``x0`` mode."""
    return math.sqrt(_acp(alphas_cumprod, t))
