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
(``∂(R q)/∂a = 2 (−(R q)_z, 0, (R q)_x)``): two cumulative sums, a gather and a handful of
products forward, scatters and reversed sums backward, ~60 calls per iteration, on the
``C`` channels only (the rest of ``Jᵀ g`` is zero). The same linear map as autograd's, to
float rounding (``tests/sampling/test_world_linear.py`` checks both against
``torch.func``, padded rows and unused keyframe slots included).
"""
from __future__ import annotations

import torch

__all__ = ["WorldLinearization", "linearize"]


def _exclusive_cumsum(v: torch.Tensor) -> torch.Tensor:
    """``y_f = Σ_{t<f} v_t`` along dim 1."""
    return torch.cumsum(v, 1) - v


def _reverse_cumsum(v: torch.Tensor) -> torch.Tensor:
    """``y_t = Σ_{f≥t} v_f`` along dim 1 (the transpose of an inclusive cumulative sum)."""
    return torch.flip(torch.cumsum(torch.flip(v, (1,)), 1), (1,))


class WorldLinearization:
    """``r``, ``J v`` and ``Jᵀ g`` of a :class:`~diffkfc.sampling.guidance.WorldTargets`
    residual at ``x`` (normalised ``[B, N, D]``); tangents and cotangents are ``[B, N, C]``
    over the first :attr:`channels` features (:meth:`pad_channels` widens to ``D``)."""

    def __init__(self, targets, x: torch.Tensor) -> None:
        j = targets.joints.shape[2]
        c = 4 + 3 * (j - 1)
        self.channels, self.dim = c, x.shape[-1]
        dt = x.dtype
        self.std = targets.std.to(dt)[:c]
        raw = x[..., :c] * self.std + targets.mean.to(dt)[:c]
        b, n = x.shape[:2]
        self.shape = (b, n, j)
        ang = _exclusive_cumsum(raw[..., 0])
        self.cos, self.sin = torch.cos(2 * ang), -torch.sin(2 * ang)                 # [B, N]
        u = torch.nn.functional.pad(raw[:, :-1, 1:3], (0, 0, 1, 0))                  # u_{f-1}, 0 at f = 0
        self.step_x = u[..., 0] * self.cos + u[..., 1] * self.sin                     # s_f
        self.step_z = u[..., 1] * self.cos - u[..., 0] * self.sin
        self.idx = targets.idx                                                        # [B, K]
        k = self.idx.shape[1]
        self.cos_k, self.sin_k = self.cos.gather(1, self.idx), self.sin.gather(1, self.idx)
        ric = raw[..., 4:].unflatten(-1, (j - 1, 3))
        ric_k = ric.gather(1, self.idx[..., None, None].expand(b, k, j - 1, 3))       # [B, K, J-1, 3]
        ck, sk = self.cos_k[..., None], self.sin_k[..., None]
        self.q_x = ric_k[..., 0] * ck + ric_k[..., 2] * sk                            # R p at the keyframes
        self.q_z = ric_k[..., 2] * ck - ric_k[..., 0] * sk
        self.weight = (targets.ok[..., None].to(dt) * targets.joint_w.to(dt))[..., None]  # [B, K, J, 1]
        self.residual = targets.residual(x)

    def pad_channels(self, v: torch.Tensor) -> torch.Tensor:
        """``[B, N, C]`` -> ``[B, N, D]`` (zeros beyond the residual's channels)."""
        return torch.nn.functional.pad(v, (0, self.dim - self.channels))

    def _gather(self, v: torch.Tensor) -> torch.Tensor:
        idx = self.idx.view(*self.idx.shape, *([1] * (v.dim() - 2))).expand(-1, -1, *v.shape[2:])
        return v.gather(1, idx)

    def jvp(self, v: torch.Tensor) -> torch.Tensor:
        """``J v``: ``[B, N, C]`` (normalised features) -> ``[B, K, J, 3]``."""
        b, n, j = self.shape
        d = v * self.std
        dang = _exclusive_cumsum(d[..., 0])
        du = torch.nn.functional.pad(d[:, :-1, 1:3], (0, 0, 1, 0))
        dsx = du[..., 0] * self.cos + du[..., 1] * self.sin - 2 * dang * self.step_z
        dsz = du[..., 1] * self.cos - du[..., 0] * self.sin + 2 * dang * self.step_x
        droot = torch.cumsum(torch.stack([dsx, dsz], -1), 1)                          # [B, N, 2]
        dang_k = self._gather(dang)[..., None]
        droot_k = self._gather(droot)
        dh_k = self._gather(d[..., 3])
        dp = self._gather(d[..., 4:]).unflatten(-1, (j - 1, 3))
        ck, sk = self.cos_k[..., None], self.sin_k[..., None]
        ox, oz = droot_k[..., :1], droot_k[..., 1:]
        jx = dp[..., 0] * ck + dp[..., 2] * sk - 2 * dang_k * self.q_z + ox
        jz = dp[..., 2] * ck - dp[..., 0] * sk + 2 * dang_k * self.q_x + oz
        joints = torch.stack([jx, dp[..., 1], jz], -1)                                # [B, K, J-1, 3]
        root = torch.stack([droot_k[..., 0], dh_k, droot_k[..., 1]], -1)[:, :, None]
        return torch.cat([root, joints], 2) * self.weight

    def vjp(self, g: torch.Tensor) -> torch.Tensor:
        """``Jᵀ g``: ``[B, K, J, 3]`` -> ``[B, N, C]`` (normalised features)."""
        b, n, j = self.shape
        k = self.idx.shape[1]
        g = g * self.weight
        g0, gj = g[:, :, 0], g[:, :, 1:]
        ck, sk = self.cos_k[..., None], self.sin_k[..., None]
        gx, gy, gz = gj[..., 0], gj[..., 1], gj[..., 2]
        cot_p = torch.stack([gx * ck - gz * sk, gy, gx * sk + gz * ck], -1).flatten(2)  # [B, K, 3 (J-1)]
        cot_ang_k = 2 * (gz * self.q_x - gx * self.q_z).sum(-1)                         # [B, K]
        cot_root_k = torch.stack([g0[..., 0] + gx.sum(-1), g0[..., 2] + gz.sum(-1)], -1)  # [B, K, 2]
        # every per-keyframe cotangent into its frame: [h, root x, root z, heading, p (3 (J-1))]
        per_k = torch.cat([g0[..., 1:2], cot_root_k, cot_ang_k[..., None], cot_p], -1)
        frames = torch.zeros(b, n, per_k.shape[-1], dtype=g.dtype, device=g.device)
        frames = frames.scatter_add(1, self.idx[..., None].expand(b, k, per_k.shape[-1]), per_k)
        big = _reverse_cumsum(frames[..., 1:3])                                        # ∂/∂s_t of o_f, f ≥ t
        cot_u = torch.stack([big[..., 0] * self.cos - big[..., 1] * self.sin,
                             big[..., 0] * self.sin + big[..., 1] * self.cos], -1)   # ∂/∂u_{t-1}
        cot_ang = frames[..., 3] + 2 * (big[..., 1] * self.step_x - big[..., 0] * self.step_z)
        cot_w = _reverse_cumsum(cot_ang) - cot_ang                                     # a_f = Σ_{t<f} ω_t
        cot_u = torch.nn.functional.pad(cot_u[:, 1:], (0, 0, 0, 1))                  # u_t enters frame t + 1
        out = torch.cat([cot_w[..., None], cot_u, frames[..., :1], frames[..., 4:]], -1)
        return out * self.std


def linearize(targets, x: torch.Tensor) -> WorldLinearization:
    """:class:`WorldLinearization` of ``targets.residual`` at ``x``."""
    return WorldLinearization(targets, x)
