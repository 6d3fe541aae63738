"""Rasterization in torch: triangles in clip space -> z-buffer of (depth, triangle id).

The method is 2D homogeneous rasterization (Olano & Greer 1997). For a
triangle with clip-space vertices ``v_k = (x_k, y_k, w_k)`` the edge functions
``e_k = v_{k+1} x v_{k+2}`` evaluated at a pixel centre ``p = (x_ndc, y_ndc, 1)``
give ``b_k = e_k . p``, proportional to the perspective-correct barycentrics:
``lambda_k = b_k / sum(b)``, and the eye depth of the point is
``w = det / sum(b)``. A pixel is covered when every ``b_k`` has the sign of
``det`` (so the point is in front of the eye), and drawn when its depth lies
in [near, far] -- which is what OpenGL's clipping against the near and far
planes gives, without splitting triangles. The screen bounding box is that of
the triangle clipped to the near plane, so a triangle crossing the camera plane
covers only what it must.

Pixels exactly on an edge go to one side only (a tie rule on the edge
direction, exact because a shared edge has exactly negated edge functions), so
a mesh is drawn watertight with no pixel drawn twice.

Visibility is one int64 ``scatter_reduce_(amin)`` of keys
``(float32_bits(depth) << 32) | triangle_id`` per pixel. Work is split in
chunks of triangles and of candidate pixels, so cost and memory grow with
(triangles + covered pixels), never with their product.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from .cameras import FAR, NEAR

EMPTY = torch.iinfo(torch.int64).max
#: candidate (triangle, pixel) pairs processed at once
CANDIDATE_CHUNK = 1 << 20


@dataclass(frozen=True)
class Fragments:
    """Visibility of a rasterized batch (channels-last, PyTorch3D-like).

    Attributes:
        tri_id: ``(B, H, W)`` int64 triangle index drawn at each pixel, -1 where none.
        bary: ``(B, H, W, 3)`` perspective-correct barycentrics, 0 where none.
        depth: ``(B, H, W)`` eye-space depth along the view axis, 0 where none.
        mask: ``(B, H, W)`` bool, a triangle is drawn.
    """

    tri_id: torch.Tensor
    bary: torch.Tensor
    depth: torch.Tensor
    mask: torch.Tensor


def new_zbuffer(b: int, h: int, w: int, device=None) -> torch.Tensor:
    """An empty z-buffer ``(B * H * W,)`` int64."""
    return torch.full((b * h * w,), EMPTY, dtype=torch.int64, device=device)


def edge_functions(tri: torch.Tensor):
    """Edge-function coefficients ``(..., 3, 3)`` and determinant ``(...)`` of ``tri (..., 3, 3)``.

    Row k is ``v_{k+1} x v_{k+2}``; ``b_k(p) = row_k . (px, py, 1)``.
    """
    v0, v1, v2 = tri.unbind(-2)
    e = torch.stack([_cross(v1, v2), _cross(v2, v0), _cross(v0, v1)], -2)
    det = (v0 * e[..., 0, :]).sum(-1)
    return e, det


def _cross(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``a x b`` from separate multiplies and subtractions, so ``a x b == -(b x a)`` exactly.

    (``torch.linalg.cross`` may fuse multiply-adds, which breaks the exact
    antisymmetry that makes shared edges watertight.)
    """
    a0, a1, a2 = a.unbind(-1)
    b0, b1, b2 = b.unbind(-1)
    return torch.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], -1)


def _screen_bbox(tri: torch.Tensor, h: int, w: int):
    """Pixel rows/cols ``[r0, r1] x [c0, c1]`` that may hold centres of the near-clipped triangle."""
    xs, ys, ws = tri[..., 0], tri[..., 1], tri[..., 2]  # (T, 3)
    big = torch.finfo(tri.dtype).max
    front = ws >= NEAR
    safe_w = torch.where(front, ws, torch.ones_like(ws))
    px = torch.where(front, xs / safe_w, torch.full_like(xs, big))
    py = torch.where(front, ys / safe_w, torch.full_like(ys, big))
    nx = torch.where(front, xs / safe_w, torch.full_like(xs, -big))
    ny = torch.where(front, ys / safe_w, torch.full_like(ys, -big))
    lo_x, lo_y, hi_x, hi_y = [px.amin(-1)], [py.amin(-1)], [nx.amax(-1)], [ny.amax(-1)]
    for a, b in ((0, 1), (1, 2), (2, 0)):  # edges crossing the near plane
        wa, wb = ws[..., a], ws[..., b]
        cross = (wa - NEAR) * (wb - NEAR) < 0
        t = torch.where(cross, (NEAR - wa) / torch.where(cross, wb - wa, torch.ones_like(wa)), torch.zeros_like(wa))
        ix = (xs[..., a] + t * (xs[..., b] - xs[..., a])) / NEAR
        iy = (ys[..., a] + t * (ys[..., b] - ys[..., a])) / NEAR
        lo_x.append(torch.where(cross, ix, torch.full_like(ix, big)))
        lo_y.append(torch.where(cross, iy, torch.full_like(iy, big)))
        hi_x.append(torch.where(cross, ix, torch.full_like(ix, -big)))
        hi_y.append(torch.where(cross, iy, torch.full_like(iy, -big)))
    xmin = torch.stack(lo_x, -1).amin(-1)
    xmax = torch.stack(hi_x, -1).amax(-1)
    ymin = torch.stack(lo_y, -1).amin(-1)
    ymax = torch.stack(hi_y, -1).amax(-1)
    # pixel c has its centre at x_ndc = 2 (c + 0.5) / W - 1; row r at y_ndc = 1 - 2 (r + 0.5) / H.
    # A small margin keeps centres on the box edge; the edge functions decide exactly.
    eps = 1e-3
    cmin = ((xmin + 1) * (w / 2) - 0.5 - eps).clamp(-1, w)
    cmax = ((xmax + 1) * (w / 2) - 0.5 + eps).clamp(-1, w)
    rmin = ((1 - ymax) * (h / 2) - 0.5 - eps).clamp(-1, h)
    rmax = ((1 - ymin) * (h / 2) - 0.5 + eps).clamp(-1, h)
    c0 = torch.ceil(cmin).long().clamp(0, w - 1)
    c1 = torch.floor(cmax).long().clamp(max=w - 1)
    r0 = torch.ceil(rmin).long().clamp(0, h - 1)
    r1 = torch.floor(rmax).long().clamp(max=h - 1)
    return r0, r1, c0, c1


def rasterize_clip(tri: torch.Tensor, h: int, w: int, zbuf: torch.Tensor, id_offset: int = 0,
                   candidate_chunk: int = CANDIDATE_CHUNK) -> None:
    """Rasterize triangles into ``zbuf`` in place.

    Args:
        tri: ``(B, T, 3, 3)`` clip-space (x, y, w) of T triangles for each of B views.
        h, w: image size.
        zbuf: ``(B * H * W,)`` int64 from :func:`new_zbuffer`.
        id_offset: triangle ``t`` of this call is recorded as ``id_offset + t``.
    """
    b, t = tri.shape[:2]
    flat = tri.reshape(b * t, 3, 3)
    e, det = edge_functions(flat)
    r0, r1, c0, c1 = _screen_bbox(flat, h, w)
    nr = (r1 - r0 + 1).clamp(min=0)
    nc = (c1 - c0 + 1).clamp(min=0)
    count = nr * nc
    keep = (count > 0) & (det != 0) & torch.isfinite(det)
    idx = keep.nonzero()[:, 0]
    if idx.numel() == 0:
        return
    sgn = torch.sign(det[idx])
    e = e[idx] * sgn[:, None, None]  # covered <=> every b_k >= 0
    adet = det[idx].abs()
    # tie rule for centres exactly on an edge: keep the edge whose (a, b) is "left/top"
    ea, eb = e[..., 0], e[..., 1]
    tie = (ea > 0) | ((ea == 0) & (eb > 0))  # (K, 3)
    view = idx // t
    tid = (idx - view * t) + id_offset
    r0, c0, nc, count = r0[idx], c0[idx], nc[idx], count[idx]
    base_pix = view * (h * w)
    xs = (torch.arange(w, device=tri.device, dtype=tri.dtype) + 0.5) * (2.0 / w) - 1
    ys = 1 - (torch.arange(h, device=tri.device, dtype=tri.dtype) + 0.5) * (2.0 / h)
    ends = torch.cumsum(count, 0)
    starts = ends - count
    total = int(ends[-1])
    # candidates are processed in ranges of candidate_chunk, whatever the triangles' sizes
    for a in range(0, total, candidate_chunk):
        z = min(a + candidate_chunk, total)
        lim = torch.tensor([a, z - 1], device=ends.device)
        tlo, thi = torch.searchsorted(ends, lim, right=True).tolist()
        thi += 1
        part = torch.minimum(ends[tlo:thi], torch.tensor(z, device=ends.device)) - \
            torch.maximum(starts[tlo:thi], torch.tensor(a, device=ends.device))
        k = torch.repeat_interleave(torch.arange(tlo, thi, device=ends.device), part, output_size=z - a)
        off = torch.arange(a, z, device=ends.device) - starts[k]
        _candidates(k, off, e, adet, tie, tid, r0, c0, nc, base_pix, xs, ys, w, zbuf)


def _candidates(k, off, e, adet, tie, tid, r0, c0, nc, base_pix, xs, ys, w, zbuf):
    """Test candidate pixels ``off`` (row-major in its box) of triangles ``k``; scatter the hits."""
    ncol = nc[k]
    dr = off // ncol
    r = r0[k] + dr
    c = c0[k] + (off - dr * ncol)
    ek = e[k]  # (N, 3, 3)
    px = xs[c]
    py = ys[r]
    bk = ek[..., 0] * px[:, None] + ek[..., 1] * py[:, None] + ek[..., 2]  # (N, 3)
    inside = ((bk > 0) | ((bk == 0) & tie[k])).all(-1)
    s = bk.sum(-1)
    inside &= s > 0
    depth = adet[k] / torch.where(inside, s, torch.ones_like(s))
    inside &= (depth >= NEAR) & (depth <= FAR)
    sel = inside.nonzero()[:, 0]
    if sel.numel() == 0:
        return
    ks = k[sel]
    d32 = depth[sel].to(torch.float32)
    key = (d32.view(torch.int32).to(torch.int64) << 32) | tid[ks]
    pix = base_pix[ks] + r[sel] * w + c[sel]
    zbuf.scatter_reduce_(0, pix, key, reduce="amin")


def resolve(zbuf: torch.Tensor, b: int, h: int, w: int):
    """``(tri_id (B, H, W) int64 with -1 where empty, mask (B, H, W) bool)``."""
    mask = zbuf != EMPTY
    tid = torch.where(mask, zbuf & 0xFFFFFFFF, torch.full_like(zbuf, -1))
    return tid.view(b, h, w), mask.view(b, h, w)


def barycentrics(tri: torch.Tensor, px: torch.Tensor, py: torch.Tensor):
    """Perspective-correct barycentrics ``(..., 3)`` and eye depth ``(...)`` at NDC ``(px, py)``.

    ``tri (..., 3, 3)`` clip-space (x, y, w) of the triangle covering each pixel.
    """
    e, det = edge_functions(tri)
    bk = e[..., 0] * px[..., None] + e[..., 1] * py[..., None] + e[..., 2]
    s = bk.sum(-1)
    s = torch.where(s == 0, torch.ones_like(s), s)
    lam = bk / s[..., None]
    return lam, det / s


def rasterize(verts: torch.Tensor, faces: torch.Tensor, cameras, triangle_chunk: int = 1 << 18) -> Fragments:
    """Rasterize a triangle mesh for every camera (the general entry point).

    Args:
        verts: ``(V, 3)`` or ``(1 or B, V, 3)`` world positions.
        faces: ``(F, 3)`` int64 vertex indices.
        cameras: a :class:`~texrelief.cameras.Cameras` of B views.

    Returns:
        :class:`Fragments` with ``(B, H, W)`` fields.

    Example:
        >>> from texrelief.cameras import Cameras
        >>> v = torch.tensor([[-1., 0, -1], [1, 0, -1], [0, 0, 1]])
        >>> cams = Cameras.look_at((0, 3, 0), up=(0, 0, -1), width=8, height=6)
        >>> rasterize(v, torch.tensor([[0, 1, 2]]), cams).tri_id.shape
        torch.Size([1, 6, 8])
    """
    if verts.dim() == 2:
        verts = verts[None]
    b = len(cameras)
    h, w = cameras.height, cameras.width
    mats = cameras.full_matrix().to(verts.dtype)
    vh = torch.cat([verts, torch.ones_like(verts[..., :1])], -1)  # (Bv, V, 4)
    clip = torch.einsum("bij,bvj->bvi", mats[:, [0, 1, 3]], vh.expand(b, -1, -1))  # (B, V, 3)
    zbuf = new_zbuffer(b, h, w, verts.device)
    for f0 in range(0, faces.shape[0], triangle_chunk):
        f = faces[f0:f0 + triangle_chunk]
        rasterize_clip(clip[:, f], h, w, zbuf, id_offset=f0)
    tid, mask = resolve(zbuf, b, h, w)
    safe = tid.clamp(min=0)
    tri = torch.gather(clip, 1, faces[safe.view(b, -1)].view(b, -1, 1).expand(-1, -1, 3)).view(b, h, w, 3, 3)
    xs = (torch.arange(w, device=verts.device, dtype=verts.dtype) + 0.5) * (2.0 / w) - 1
    ys = 1 - (torch.arange(h, device=verts.device, dtype=verts.dtype) + 0.5) * (2.0 / h)
    lam, depth = barycentrics(tri, xs.view(1, 1, w).expand(b, h, w), ys.view(1, h, 1).expand(b, h, w))
    m = mask[..., None]
    return Fragments(tid, torch.where(m, lam, torch.zeros_like(lam)), torch.where(mask, depth, torch.zeros_like(depth)),
                     mask)
