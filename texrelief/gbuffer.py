"""Perspective-correct interpolation of the grid's attributes -> :class:`GBuffer`.

Deferred shading works on these per-pixel buffers only (SCENE.md, "Buffers").
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from .grid import Heightfield, triangle_corners
from .raster import barycentrics


@dataclass(frozen=True)
class GBuffer:
    """Per-pixel surface attributes of B views, channels-last.

    Attributes:
        mask: ``(B, H, W)`` bool, the surface is drawn (before parallax discard).
        depth: ``(B, H, W)`` eye-space distance along the view axis, world units; 0 where empty.
        position: ``(B, H, W, 3)`` world point drawn; 0 where empty.
        uv: ``(B, H, W, 2)`` perspective-correct texture coordinates; 0 where empty.
        normal: ``(B, H, W, 3)`` unit interpolated vertex normal of the (displaced) grid; 0 where empty.
        tri_id: ``(B, H, W)`` int64 triangle index (see :mod:`texrelief.grid`), -1 where empty.
        bary: ``(B, H, W, 3)`` perspective-correct barycentrics; 0 where empty.
    """

    mask: torch.Tensor
    depth: torch.Tensor
    position: torch.Tensor
    uv: torch.Tensor
    normal: torch.Tensor
    tri_id: torch.Tensor
    bary: torch.Tensor

    @property
    def shape(self):
        return tuple(self.mask.shape)


def grid_gbuffer(hf: Heightfield, vnormals: torch.Tensor | None, tri_id: torch.Tensor, mask: torch.Tensor,
                 mats: torch.Tensor, view_index: torch.Tensor | None = None) -> GBuffer:
    """Interpolate the grid's attributes at the drawn triangles.

    Args:
        hf: the grid; ``hf.y`` has M = 1 or B elements.
        vnormals: ``(M, n+1, n+1, 3)`` vertex normals, or None for a flat grid (+y).
        tri_id, mask: ``(B, H, W)`` from :func:`texrelief.raster.resolve`.
        mats: ``(B, 4, 4)`` world-to-clip matrices of the views.
        view_index: optional ``(B,)`` material element of each view (default: 0 if M = 1 else b).
    """
    b, h, w = tri_id.shape
    n = hf.n
    dt = hf.y.dtype
    dev = hf.y.device
    safe = tri_id.clamp(min=0).view(b, -1)
    ci, cj = triangle_corners(n, safe)  # (B, P, 3)
    m = hf.y.shape[0]
    if view_index is None:
        view_index = torch.arange(b, device=dev) if m > 1 else torch.zeros(b, dtype=torch.long, device=dev)
    flat_idx = (view_index[:, None, None] * (n + 1) + ci) * (n + 1) + cj  # (B, P, 3)
    x = hf.xz(cj)
    z = hf.xz(ci)
    y = hf.y.reshape(-1)[flat_idx]
    pos = torch.stack([x, y, z], -1)  # (B, P, 3, 3): pixel, corner, xyz
    rows = mats[:, [0, 1, 3]].to(dt)  # (B, 3, 4)
    clip = torch.einsum("bkj,bpcj->bpck", rows[..., :3], pos) + rows[:, None, None, :, 3]
    xs = (torch.arange(w, device=dev, dtype=dt) + 0.5) * (2.0 / w) - 1
    ys = 1 - (torch.arange(h, device=dev, dtype=dt) + 0.5) * (2.0 / h)
    px = xs.view(1, 1, w).expand(b, h, w).reshape(b, -1)
    py = ys.view(1, h, 1).expand(b, h, w).reshape(b, -1)
    lam, depth = barycentrics(clip, px, py)  # (B, P, 3), (B, P)
    mk = mask.view(b, -1, 1)
    lam = torch.where(mk, lam, torch.zeros_like(lam))
    depth = torch.where(mask.view(b, -1), depth, torch.zeros_like(depth))
    position = (lam[..., None] * pos).sum(-2)
    u = cj.to(dt) / n
    v = 1.0 - ci.to(dt) / n
    uv = torch.stack([(lam * u).sum(-1), (lam * v).sum(-1)], -1)
    if vnormals is None:
        nrm = torch.zeros_like(position)
        nrm[..., 1] = 1.0
    else:
        vn = vnormals.reshape(-1, 3)[flat_idx]  # (B, P, 3, 3)
        nrm = torch.nn.functional.normalize((lam[..., None] * vn).sum(-2), dim=-1)
    nrm = torch.where(mk, nrm, torch.zeros_like(nrm))
    return GBuffer(mask=mask, depth=depth.view(b, h, w), position=position.view(b, h, w, 3),
                   uv=uv.view(b, h, w, 2), normal=nrm.view(b, h, w, 3), tri_id=tri_id,
                   bary=lam.view(b, h, w, 3))
