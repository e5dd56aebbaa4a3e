"""The world-joint residual of placed keyframes, linearised: ``J v`` and ``Jᵀ g`` in closed form.

:meth:`diffkfc.sampling.guidance.WorldTargets.residual` maps normalised features
``x [B, N, D]`` to the world joints at the placed keyframes minus their targets,
``r [B, K, J, 3]``, through :func:`diffkfc.data.features_to_positions` (HumanML3D's
``recover_from_ric``). Only the first ``C = 4 + 3 (J − 1)`` feature channels enter it:
the root's heading velocity ``ω`` (0), its facing-frame xz velocity ``u`` (1, 2), its height
``h`` (3) and the facing-frame joints ``p_j`` (4 …). With ``a_f = Σ_{t<f} ω_t`` the heading,
``R_f`` the rotation about y by it (``cos 2a``, ``−sin 2a``, as the decoder), the root's step
into frame ``f`` ``s_f = R_f u_{f−1}`` (``s_0 = 0``) and ``o_f = Σ_{t≤f} s_t`` its xz position::

    joint 0 (root) at frame f:  (o_f,x, h_f, o_f,z)
    joint j ≥ 1:                R_f p_j,f + (o_f,x, 0, o_f,z)

Each Gauss–Newton step of the world-space guidance runs conjugate-gradient iterations,
each a ``J v`` and a ``Jᵀ g``. Through ``torch.func`` those re-trace the whole decoder
(~750 ATen calls per iteration); here they are the derivative of the formula above
(``∂(R q)/∂a = 2 (−(R q)_z, 0, (R q)_x)``) on the ``C`` channels only (the rest of
``Jᵀ g`` is zero). Every sum over frames is a product with a 0/1 matrix made once with the
targets (:class:`~diffkfc.sampling.guidance.WorldTargets`): the heading's sum over earlier
frames (``[N, N]``), the root's sum up to each keyframe (``reach`` ``[B, K, N]``) and the
keyframes' frames (``hit``, one-hot); their transposes are the backward. No cumulative sum
and no scatter remain, so Inductor compiles a whole Gauss–Newton step into a few kernels
(its split-scan code for ``cumsum`` over more than 128 frames crashed on torch 2.11 when
an operand broadcast, pytorch/pytorch#180221), and eagerly it is fewer kernels too. The same linear map as autograd's, to
float rounding (``tests/sampling/test_world_linear.py`` checks both against
``torch.func``, padded rows and unused keyframe slots included).

CG itself runs in the residual space (:func:`~diffkfc.sampling.guidance.world_correction`):
its one product per iteration is with the normal matrix ``J P Jᵀ``
(:meth:`WorldLinearization.normal_map`), which factors through each keyframe's own
quantities and is made once per correction, so the iterations touch ``[B, K, ·]`` tensors
only and ``Jᵀ`` over every frame runs once, at the end.
"""
from __future__ import annotations

import torch

__all__ = ["WorldLinearization", "NORMAL_MATRIX_MAX", "dense_normal_matrix"]

# On CUDA :meth:`WorldLinearization.normal_map` makes the normal matrix itself, ``[B, M, M]``
# with ``M = 3 J K``, up to this many entries (batch 1 with 10 keyframes on the t2m skeleton:
# 435,600); above, it applies it in factored form (no ``M²`` memory per row).
NORMAL_MATRIX_MAX = 1 << 21


def dense_normal_matrix(rows: int, m: int, device) -> bool:
    """Whether :meth:`WorldLinearization.normal_map` makes the ``[rows, m, m]`` matrix itself by
    default: on CUDA, up to :data:`NORMAL_MATRIX_MAX` entries."""
    return torch.device(device).type == "cuda" and rows * m * m <= NORMAL_MATRIX_MAX


class WorldLinearization:
    """``r``, ``J v`` and ``Jᵀ g`` of a :class:`~diffkfc.sampling.guidance.WorldTargets`
    residual at ``x`` (normalised ``[B, N, D]``); tangents and cotangents are ``[B, N, C]``
    over the first :attr:`channels` features (:meth:`pad_channels` widens to ``D``).

    Rotations about y act on ``(x, y, z)`` as ``v · (c, 1, c) + flip(v) · (s, 0, −s)``
    (``flip``: ``(z, y, x)``), and on ``(x, z)`` pairs the same way, so each is two products
    and a flip, and its transpose the same with the flip after the product."""

    def __init__(self, targets, x: torch.Tensor) -> None:
        j = targets.joints.shape[2]
        c = 4 + 3 * (j - 1)
        self.channels, self.dim = c, x.shape[-1]
        dt = x.dtype
        const = targets.constants(dt)
        std, mean, root_xz, self.weight, joints = const[:5]
        pair_s, pair_perp, axis_c, axis_y, axis_s, axis_perp = const.signs[:, None]     # [1, 3] each
        self.std, self.std_sq, self.pad, self.eye = std[:c], const.std_sq[:c], const.pad, const.eye
        self.neg_std_pad = const.neg_std_pad                                          # −std · P: the correction's scale
        raw = torch.addcmul(mean[:c], x[..., :c], self.std)
        b, n = x.shape[:2]
        self.shape = (b, n, j)
        self.earlier = targets.earlier.to(dt)                                         # [N, N]: t < f
        self.reach = targets.reach.to(dt)                                             # [B, K, N]: t <= idx_k
        self.hit = targets.hit.to(dt)                                                 # [B, K, N]: t == idx_k
        ang = raw[..., 0] @ self.earlier                                              # a_f = Σ_{t<f} ω_t
        cos, sin = torch.cos(2 * ang)[..., None], torch.sin(2 * ang)[..., None]       # [B, N, 1]
        u = torch.nn.functional.pad(raw[:, :-1, 1:3], (0, 0, 1, 0))                  # u_{f-1}, 0 at f = 0
        # R on (x, z) pairs: v · (c, c) + flip(v) · (−s, s) (each a product with a constant
        # sign vector, made with the targets: no stack of slices)
        self.rot_c = cos                                                              # [B, N, 1]
        self.rot_s = sin * pair_s[..., :2]                                            # [B, N, 2]
        step = torch.addcmul(u * self.rot_c, u.flip(-1), self.rot_s)                  # s_f = R_f u_{f-1}
        self.perp = step.flip(-1) * pair_perp[..., :2]                                # ∂s_f / ∂a_f = 2 (−s_z, s_x)
        self.idx = targets.idx                                                        # [B, K]
        k = self.idx.shape[1]
        cos_k, sin_k = cos[..., 0].gather(1, self.idx), sin[..., 0].gather(1, self.idx)
        self.rot3_c = torch.addcmul(axis_y, cos_k[..., None, None], axis_c)           # (c, 1, c) [B, K, 1, 3]
        self.rot3_s = sin_k[..., None, None] * axis_s                                 # (−s, 0, s)
        ric = raw[..., 4:].unflatten(-1, (j - 1, 3))
        ric_k = ric.gather(1, self.idx[..., None, None].expand(b, k, j - 1, 3))       # [B, K, J-1, 3]
        q = torch.addcmul(ric_k * self.rot3_c, ric_k.flip(-1), self.rot3_s)           # R p at the keyframes
        self.perp3 = q.flip(-1) * axis_perp                                           # 2 (−q_z, 0, q_x)
        # (a, o_x, o_z) -> (o_x, 0, o_z): the root's xz offset of every joint (made with the
        # targets, before the loop: a host tensor here would be a copy in a recorded graph)
        self.root_xz = root_xz
        # r from the same quantities (targets.residual decodes every joint of every frame)
        offset = (self.reach @ step) @ root_xz[1:]                                    # (o_x, 0, o_z) [B, K, 3]
        root = torch.addcmul(offset, raw[..., 3].gather(1, self.idx)[..., None], axis_y)  # (o_x, h, o_z)
        world = torch.cat([root[:, :, None], q + offset[:, :, None]], 2)
        self.residual = (world - joints) * self.weight

    def pad_channels(self, v: torch.Tensor) -> torch.Tensor:
        """``[B, N, C]`` -> ``[B, N, D]`` (zeros beyond the residual's channels)."""
        return torch.nn.functional.pad(v, (0, self.dim - self.channels))

    def jvp(self, v: torch.Tensor) -> torch.Tensor:
        """``J v``: ``[B, N, C]`` (normalised features) -> ``[B, K, J, 3]``."""
        d = v * self.std
        dang = d[..., 0] @ self.earlier                                               # [B, N]
        du = torch.nn.functional.pad(d[:, :-1, 1:3], (0, 0, 1, 0))
        ds = torch.addcmul(du * self.rot_c, du.flip(-1), self.rot_s)
        ds = torch.addcmul(ds, dang[..., None], self.perp)
        heading_root = torch.cat([dang.gather(1, self.idx)[..., None], self.reach @ ds], -1)  # (a, o_x, o_z)
        pose = self.hit @ d[..., 3:]                                                  # (h, p) at the keyframes
        return self._keyframe_jvp(heading_root, pose[..., 0], pose[..., 1:].unflatten(-1, (self.shape[2] - 1, 3)))

    def _keyframe_jvp(self, heading_root: torch.Tensor, h: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
        """``W L z``: the residual's tangent from the keyframes' own quantities, the heading and
        root offset ``(a, o_x, o_z)`` ``[B, K, 3]``, the root height ``h`` ``[B, K]`` and the
        facing-frame joints ``p`` ``[B, K, J-1, 3]`` (raw units)."""
        joints = torch.addcmul(p * self.rot3_c, p.flip(-1), self.rot3_s)
        joints = torch.addcmul(joints, heading_root[..., :1, None], self.perp3)
        joints = joints + (heading_root @ self.root_xz)[:, :, None]
        root = torch.stack([heading_root[..., 1], h, heading_root[..., 2]], -1)[:, :, None]
        return torch.cat([root, joints], 2) * self.weight

    def _keyframe_vjp(self, g: torch.Tensor):
        """``Lᵀ W g``, the transpose of :meth:`_keyframe_jvp`: ``(a, (o_x, o_z), h, p)`` cotangents
        ``[B, K]``, ``[B, K, 2]``, ``[B, K]``, ``[B, K, J-1, 3]``."""
        g = g * self.weight
        g0, gj = g[:, :, 0], g[:, :, 1:]
        cot_p = gj * self.rot3_c + (gj * self.rot3_s).flip(-1)                       # Rᵀ g
        cot_ang_k = (gj * self.perp3).sum((-1, -2))                                   # [B, K]
        tot = gj.sum(2) + g0                                                          # [B, K, 3]: x, z -> o
        return cot_ang_k, tot[..., ::2], g0[..., 1], cot_p

    def vjp(self, g: torch.Tensor, scale: torch.Tensor | None = None) -> torch.Tensor:
        """``Jᵀ g``: ``[B, K, J, 3]`` -> ``[B, N, C]`` (normalised features), times ``scale``
        (broadcast to ``[B, N, C]``) where given — the feature std folded with a sign or a mask."""
        cot_ang_k, cot_o, cot_h, cot_p = self._keyframe_vjp(g)
        # every keyframe's cotangent into its frame: (a, h, p)
        per_k = torch.cat([cot_ang_k[..., None], cot_h[..., None], cot_p.flatten(2)], -1)
        frames = self.hit.mT @ per_k                                                  # [B, N, 2 + 3 (J - 1)]
        big = self.reach.mT @ cot_o                                                   # ∂/∂s_t of o_k, t <= idx_k
        cot_u = big * self.rot_c + (big * self.rot_s).flip(-1)                        # ∂/∂u_{t-1}
        cot_ang = frames[..., 0] + (big * self.perp).sum(-1)
        out = torch.cat([(cot_ang @ self.earlier.mT)[..., None],                     # a_f = Σ_{t<f} ω_t
                         torch.nn.functional.pad(cot_u[:, 1:], (0, 0, 0, 1)),          # u_t enters frame t + 1
                         frames[..., 1:]], -1)
        return out * (self.std if scale is None else scale)

    def normal_map(self, dense: bool | None = None):
        """``y -> J P Jᵀ y`` on ``[B, K, J, 3]`` (``P``: the targets' real frames), the
        normal matrix of the residual space, as a function.

        ``J = W L G S``: ``S`` the feature std, ``G`` the features' map to each keyframe's
        own quantities ``z_k = (a, o_x, o_z, h, p)`` and ``W L`` theirs to the residual
        (:meth:`_keyframe_jvp`, local to the keyframe). So ``J P Jᵀ = W L Σ Lᵀ W`` with
        ``Σ = G S² P Gᵀ``, made here once: ``h`` and ``p`` read only their keyframe's frame, so
        their part of ``Σ`` is diagonal (``std² · P`` at the frame); the heading and root
        offsets ``(a, o)`` read channels 0-2 of every earlier frame, and theirs is a dense
        ``[3K, 3K]`` block per row (from ``Gᵀ`` on the ``3K`` unit cotangents). Applying it
        touches only ``[B, K, ·]`` tensors, where ``J v`` and ``Jᵀ g`` run over every frame.

        ``dense``: make ``A`` itself (``[B, M, M]``, ``M = 3 J K``; :meth:`_normal_matrix`: two
        batched products and the joints' ``3 × 3`` blocks), so that a product is one batched
        matvec instead of ~22 small operations. Default: on CUDA up to
        :data:`NORMAL_MATRIX_MAX` entries (a few rows: there each small operation is a kernel
        launch's latency); on the CPU, where making ``A`` costs more than it saves, never."""
        b, k = self.idx.shape
        j = self.shape[2]
        p, eye = self.pad, self.eye                                                   # eye: [max(K, 3)]²
        # Gᵀ on the unit cotangents of a_k (channel 0 only) and of o_k (channels 0-2), [B, K, ·, N, 3]
        e_a = torch.nn.functional.pad((self.hit @ self.earlier.mT)[..., None], (0, 2))  # [B, K, N, 3]
        big = self.reach[:, :, None, :, None] * eye[:2, None, :2]                     # [B, K, 2, N, 2]
        cot_u = big * self.rot_c[:, None, None] + (big * self.rot_s[:, None, None]).flip(-1)
        cot_ang = (big * self.perp[:, None, None]).sum(-1)                            # [B, K, 2, N]
        e_o = torch.cat([(cot_ang @ self.earlier.mT)[..., None],
                         torch.nn.functional.pad(cot_u[..., 1:, :], (0, 0, 0, 1))], -1)  # [B, K, 2, N, 3]
        e = torch.cat([e_a[:, :, None], e_o], 2).flatten(3).flatten(1, 2)            # [B, 3K, 3N], (k, (a, o_x, o_z))
        w = (p[..., None] * self.std_sq[:3]).flatten(1)                               # S² P on channels 0-2
        sigma_ao = (e * w[:, None]) @ e.mT                                            # [B, 3K, 3K]
        sigma_hp = (self.hit @ p[..., None]) * self.std_sq[3:]                        # [B, K, C - 3]
        sigma_h, sigma_p = sigma_hp[..., 0], sigma_hp[..., 1:].unflatten(-1, (j - 1, 3))

        m = k * j * 3
        if dense is None:
            dense = dense_normal_matrix(b, m, p.device)
        if dense:
            a = self._normal_matrix(sigma_ao, sigma_h, sigma_p)                       # [B, M, M]
            return lambda y: (a @ y.flatten(1)[..., None]).view(y.shape)

        def apply(y: torch.Tensor) -> torch.Tensor:
            cot_a, cot_o, cot_h, cot_p = self._keyframe_vjp(y)
            z = sigma_ao @ torch.cat([cot_a[..., None], cot_o], -1).flatten(1)[..., None]  # [B, 3K, 1]
            return self._keyframe_jvp(z.view(b, k, 3), cot_h * sigma_h, cot_p * sigma_p)

        return apply

    def _normal_matrix(self, sigma_ao: torch.Tensor, sigma_h: torch.Tensor, sigma_p: torch.Tensor) -> torch.Tensor:
        """``A = W L Σ Lᵀ W`` itself, ``[B, M, M]`` over ``(k, j, c)``: ``U Σ_ao Uᵀ`` with ``U = W L``
        on the heading and root offsets (``[M, 3K]``, block-diagonal over the keyframes: a
        keyframe's residual reads only its own ``(a, o_x, o_z)``), plus ``W L`` on the height
        and joints, which is local to each joint: a ``3 × 3`` block ``w² R diag(σ_p) Rᵀ`` per
        joint (``R`` the keyframe's rotation; the root's ``diag(0, w² σ_h, 0)``) on the diagonal."""
        b, k = self.idx.shape
        j = self.shape[2]
        eye3 = self.eye[:3, :3]
        # U: ∂r_{k, j, c} / ∂(a, o_x, o_z)_k = w_{k, j} (perp3_{k, j, c}, root_xz[1, c], root_xz[2, c])
        perp3 = torch.nn.functional.pad(self.perp3, (0, 0, 1, 0))                     # [B, K, J, 3], 0 at the root
        u = torch.addcmul(self.root_xz.mT, perp3[..., None], eye3[0]) * self.weight[..., None]  # [B, K, J, 3, 3]
        u = (u.flatten(2, 3)[:, :, :, None, :] * self.eye[:k, None, :k, None]).reshape(b, 3 * j * k, 3 * k)
        a = (u @ sigma_ao) @ u.mT                                                     # [B, M, M]
        # R = diag(rot3_c) + diag(rot3_s) · flip on (x, y, z); the root's is I
        rot = torch.addcmul(self.rot3_c.mT * eye3, self.rot3_s.mT, eye3.flip(-1))     # [B, K, 3, 3]
        rot = torch.cat([eye3.expand(b, k, 1, 3, 3), rot[:, :, None].expand(b, k, j - 1, 3, 3)], 2)
        sigma = torch.cat([(sigma_h[..., None] * eye3[1])[:, :, None], sigma_p], 2)  # [B, K, J, 3]: (0, σ_h, 0) at the root
        blocks = ((rot * sigma[..., None, :]) @ rot.mT) * self.weight[..., None].square()  # [B, K, J, 3, 3]
        a.view(b, k * j, 3, k * j, 3).diagonal(dim1=1, dim2=3).add_(blocks.flatten(1, 2).permute(0, 2, 3, 1))
        return a

