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

from ._compile import maybe_compiled
from .cameras import FAR, NEAR, pixel_centre_ndc
from .grid import Heightfield, lattice_clip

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


def _near_clipped_box(tri: torch.Tensor):
    """NDC box ``(xmin, xmax, ymin, ymax)`` of triangles that cross the near plane: the corners in
    front and the points where the edges cross the plane."""
    xs, ys, ws = tri.unbind(-1)  # (T, 3) each
    front = ws >= NEAR
    big = torch.finfo(tri.dtype).max
    ws_safe = torch.where(front, ws, torch.ones_like(ws))
    px, py = xs / ws_safe, ys / ws_safe
    lo_x = [torch.where(front, px, torch.full_like(px, big))]
    hi_x = [torch.where(front, px, torch.full_like(px, -big))]
    lo_y = [torch.where(front, py, torch.full_like(py, big))]
    hi_y = [torch.where(front, py, torch.full_like(py, -big))]
    for i, j in ((0, 1), (1, 2), (2, 0)):
        wa, wb = ws[:, i], ws[:, j]
        cross = (wa - NEAR) * (wb - NEAR) < 0
        t = torch.where(cross, (NEAR - wa) / torch.where(cross, wb - wa, torch.ones_like(wa)), torch.zeros_like(wa))
        ix = (xs[:, i] + t * (xs[:, j] - xs[:, i])) / NEAR
        iy = (ys[:, i] + t * (ys[:, j] - ys[:, i])) / NEAR
        lo_x.append(torch.where(cross, ix, torch.full_like(ix, big))[:, None])
        hi_x.append(torch.where(cross, ix, torch.full_like(ix, -big))[:, None])
        lo_y.append(torch.where(cross, iy, torch.full_like(iy, big))[:, None])
        hi_y.append(torch.where(cross, iy, torch.full_like(iy, -big))[:, None])
    return (torch.cat(lo_x, -1).amin(-1), torch.cat(hi_x, -1).amax(-1), torch.cat(lo_y, -1).amin(-1),
            torch.cat(hi_y, -1).amax(-1))


def _pixel_box(xmin, xmax, ymin, ymax, h: int, w: int):
    """Rows/cols ``r0, nr, c0, nc`` of the pixel centres in an NDC box (``nr, nc <= 0``: none).

    Pixel c has its centre at x_ndc = 2 (c + 0.5) / W - 1; row r at y_ndc = 1 - 2 (r + 0.5) / H.
    A small margin keeps centres on the box edge; the edge functions decide exactly.
    """
    eps = 1e-3
    c0 = torch.ceil(((xmin + 1) * (w / 2) - 0.5 - eps).clamp(-1, w)).long().clamp(0, w - 1)
    c1 = torch.floor(((xmax + 1) * (w / 2) - 0.5 + eps).clamp(-1, w)).long().clamp(max=w - 1)
    r0 = torch.ceil(((1 - ymax) * (h / 2) - 0.5 - eps).clamp(-1, h)).long().clamp(0, h - 1)
    r1 = torch.floor(((1 - ymin) * (h / 2) - 0.5 + eps).clamp(-1, h)).long().clamp(max=h - 1)
    return r0, r1 - r0 + 1, c0, c1 - c0 + 1


#: boxes up to 16 x 16 pixels are tested as dense blocks, grouped by these widths and heights
_LEVELS = (1, 2, 3, 4, 6, 8, 12, 16)
_LARGE = len(_LEVELS) ** 2  # class of the boxes enumerated pixel by pixel
_DROPPED = _LARGE + 1  # class of the triangles that cover no pixel centre


def _size_class(nr, nc):
    lw = sum((nc > lv).long() for lv in _LEVELS)
    lh = sum((nr > lv).long() for lv in _LEVELS)
    large = (lw == len(_LEVELS)) | (lh == len(_LEVELS))
    return torch.where(large, torch.full_like(lw, _LARGE), lw * len(_LEVELS) + lh)


@maybe_compiled
def _setup(flat, h: int, w: int):
    """Per-triangle set-up: sign-normalised edge functions, tie thresholds, |det|, pixel box, size class.

    A centre exactly on an edge goes to the side whose edge normal (a, b) is "left/top":
    ``b_k > thr_k`` with ``thr_k = 0``, or ``-tiny`` (i.e. ``b_k >= 0``) on those edges. A
    shared edge has exactly negated coefficients, so exactly one of its two triangles takes
    the pixel. Triangles crossing the near plane get a provisional box (``crossing``).
    """
    # in float64, then rounded: float32 edge lines computed directly miss the shared vertex by a
    # few ulps, and on fine grids a pixel centre now and then falls in the sliver between them (a
    # hole); rounding the float64 coefficients keeps them exactly antisymmetric
    e, det = edge_functions(flat.double())
    e, det = e.to(flat.dtype), det.to(flat.dtype)
    sgn = torch.where(det < 0, -torch.ones_like(det), torch.ones_like(det))
    e = e * sgn[:, None, None]  # covered <=> every b_k >= 0
    ea, eb = e[..., 0], e[..., 1]
    tie = (ea > 0) | ((ea == 0) & (eb > 0))
    tiny = torch.finfo(e.dtype).tiny
    thr = torch.where(tie, torch.full_like(ea, -tiny), torch.zeros_like(ea))
    xs, ys, ws = flat.unbind(-1)
    front = ws >= NEAR
    crossing = ~front.all(-1)
    ws_safe = torch.where(front, ws, torch.ones_like(ws))
    qx, qy = xs / ws_safe, ys / ws_safe
    r0, nr, c0, nc = _pixel_box(qx.amin(-1), qx.amax(-1), qy.amin(-1), qy.amax(-1), h, w)
    ok = (det != 0) & torch.isfinite(det) & front.any(-1)
    cls = torch.where(ok & (nr > 0) & (nc > 0), _size_class(nr, nc), torch.full_like(nr, _DROPPED))
    return e, thr, det.abs(), r0, nr, c0, nc, cls, crossing, ok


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
    k = torch.arange(b * t, device=tri.device)
    view = k // t
    rasterize_triangles(tri.reshape(b * t, 3, 3), view, k - view * t + id_offset, h, w, zbuf, candidate_chunk)


def rasterize_triangles(tri: torch.Tensor, view: torch.Tensor, tid: torch.Tensor, h: int, w: int,
                        zbuf: torch.Tensor, candidate_chunk: int = CANDIDATE_CHUNK) -> None:
    """Rasterize ``tri (K, 3, 3)`` clip-space (x, y, w) triangles of views ``view (K,)`` into ``zbuf``.

    ``tid (K,)`` is the id recorded for each. Small triangles (the common case)
    are tested as dense blocks of candidate pixels, grouped by box size, with
    their per-triangle data broadcast rather than gathered; larger ones
    enumerate exactly the pixels of their box. Both evaluate the same
    expression for a pixel, so the result does not depend on the path.
    """
    if tri.shape[0] == 0:
        return
    e, thr, adet, r0, nr, c0, nc, cls, crossing, ok = _setup(tri, h, w)
    cross = crossing.nonzero()[:, 0]
    if cross.numel():  # rare: the box of the part in front of the near plane
        cr0, cnr, cc0, cnc = _pixel_box(*_near_clipped_box(tri[cross]), h, w)
        r0[cross], nr[cross], c0[cross], nc[cross] = cr0, cnr, cc0, cnc
        cls[cross] = torch.where(ok[cross] & (cnr > 0) & (cnc > 0), _size_class(cnr, cnc),
                                 torch.full_like(cnr, _DROPPED))
    cls = cls.to(torch.uint8)  # sorting bytes is ~6x faster than int64
    counts = torch.bincount(cls, minlength=_DROPPED + 1).tolist()
    kept = sum(counts[:_DROPPED])
    if kept == 0:
        return
    order = torch.argsort(cls, stable=True)[:kept]  # classes contiguous, dropped ones cut
    td = _TriangleData(e=e[order], thr=thr[order], adet=adet[order], tid=tid[order], base=view[order] * (h * w),
                       r0=r0[order], c0=c0[order], nr=nr[order], nc=nc[order])
    start = 0
    for c, cnt in enumerate(counts[:_DROPPED]):
        if cnt == 0:
            continue
        if c == _LARGE:
            _rasterize_large(td.slice(start, start + cnt), h, w, zbuf, candidate_chunk)
        else:
            bw, bh = _LEVELS[c // len(_LEVELS)], _LEVELS[c % len(_LEVELS)]
            per = max(1, candidate_chunk // (bw * bh))
            for k0 in range(start, start + cnt, per):
                _rasterize_dense(td.slice(k0, min(k0 + per, start + cnt)), bh, bw, h, w, zbuf)
        start += cnt


@dataclass
class _TriangleData:
    """Per-triangle set-up of the kept triangles (sign-normalised edge functions, box, ids)."""

    e: torch.Tensor      # (K, 3, 3)
    thr: torch.Tensor    # (K, 3)
    adet: torch.Tensor   # (K,)
    tid: torch.Tensor    # (K,) triangle id
    base: torch.Tensor   # (K,) first pixel of the triangle's view in the z-buffer
    r0: torch.Tensor
    c0: torch.Tensor
    nr: torch.Tensor
    nc: torch.Tensor

    def take(self, i: torch.Tensor) -> "_TriangleData":
        return _TriangleData(**{k: v[i] for k, v in self.__dict__.items()})

    def slice(self, a: int, b: int) -> "_TriangleData":
        return _TriangleData(**{k: v[a:b] for k, v in self.__dict__.items()})


def _rasterize_dense(td: _TriangleData, bh: int, bw: int, h: int, w: int, zbuf: torch.Tensor) -> None:
    """Test every pixel of a ``bh x bw`` block at each triangle's box corner."""
    pix, key, inside = _dense_keys(td.e, td.thr, td.adet, td.tid, td.base, td.r0, td.c0, td.nr, td.nc, bh, bw, h, w)
    sel = inside.nonzero()[:, 0]  # scatter only the covered candidates (a fraction of the padded blocks)
    zbuf.scatter_reduce_(0, pix[sel], key[sel], reduce="amin")


def _cover_keys(e, thr, adet, tid, px, py):
    """Coverage and z-buffer keys of candidate pixels (all arguments broadcast together).

    ``e (..., 3, 3)`` sign-normalised edge functions, ``thr (..., 3)`` tie thresholds,
    ``adet``, ``tid`` per triangle; ``px``, ``py`` the candidates' NDC. A pixel is covered
    when every ``b_k > thr_k``, it lies in front (``sum b > 0``) and its depth
    ``|det| / sum b`` is inside [near, far]. Returns ``(inside, key)``.
    """
    inside = None
    s = None
    for k in range(3):
        bk = e[..., k, 0] * px + e[..., k, 1] * py + e[..., k, 2]
        ins = bk > thr[..., k]
        inside = ins if inside is None else inside & ins
        s = bk if s is None else s + bk
    inside = inside & (s > 0)
    depth = adet / s
    inside = inside & (depth >= NEAR) & (depth <= FAR)
    key = (depth.to(torch.float32).view(torch.int32).to(torch.int64) << 32) | tid
    return inside, key


@maybe_compiled
def _dense_keys(e, thr, adet, tid, base, r0, c0, nr, nc, bh: int, bw: int, h: int, w: int):
    """Pixel indices, z-buffer keys and coverage of the dense blocks, flattened."""
    dev = e.device
    dc = torch.arange(bw, device=dev)
    dr = torch.arange(bh, device=dev)
    ok_c = dc < nc[:, None]  # (K, bw)
    ok_r = dr < nr[:, None]  # (K, bh)
    cols = torch.where(ok_c, c0[:, None] + dc, c0[:, None])
    rows = torch.where(ok_r, r0[:, None] + dr, r0[:, None])
    px, py = pixel_centre_ndc(cols, rows, w, h, e.dtype)
    # per-triangle values as (K, 1, 1, ...) against candidates (K, bh, bw)
    inside, key = _cover_keys(e[:, None, None], thr[:, None, None], adet[:, None, None], tid[:, None, None],
                              px[:, None, :], py[:, :, None])
    inside = inside & ok_r[:, :, None] & ok_c[:, None, :]
    pix = base[:, None, None] + rows[:, :, None] * w + cols[:, None, :]
    return pix.reshape(-1), key.reshape(-1), inside.reshape(-1)


def _rasterize_large(td: _TriangleData, h: int, w: int, zbuf: torch.Tensor, candidate_chunk: int) -> None:
    """Enumerate exactly the pixels of each (large) box, in ranges of ``candidate_chunk``."""
    dev = td.e.device
    count = td.nr * td.nc
    ends = torch.cumsum(count, 0)
    starts = ends - count
    total = int(ends[-1])
    for a in range(0, total, candidate_chunk):
        z = min(a + candidate_chunk, total)
        tlo, thi = torch.searchsorted(ends, torch.tensor([a, z - 1], device=dev), right=True).tolist()
        thi += 1
        part = torch.minimum(ends[tlo:thi], torch.tensor(z, device=dev)) - \
            torch.maximum(starts[tlo:thi], torch.tensor(a, device=dev))
        k = torch.repeat_interleave(torch.arange(tlo, thi, device=dev), part, output_size=z - a)
        off = torch.arange(a, z, device=dev) - starts[k]
        ncol = td.nc[k]
        dr = off // ncol
        rows = td.r0[k] + dr
        cols = td.c0[k] + (off - dr * ncol)
        px, py = pixel_centre_ndc(cols, rows, w, h, td.e.dtype)
        inside, key = _cover_keys(td.e[k], td.thr[k], td.adet[k], td.tid[k], px, py)
        sel = inside.nonzero()[:, 0]
        zbuf.scatter_reduce_(0, (td.base[k] + rows * w + cols)[sel], key[sel], reduce="amin")


#: triangle-views projected at once by :func:`rasterize_grid`
TRIANGLES_PER_BLOCK = 1 << 20


def rasterize_grid(hf: Heightfield, cameras, triangles_per_block: int = TRIANGLES_PER_BLOCK,
                   zbuf: torch.Tensor | None = None) -> torch.Tensor:
    """Z-buffer ``(B * H * W,)`` int64 of the grid for every camera.

    The grid is streamed in blocks of quad rows, so memory is bounded by the
    block and the image, whatever the grid size. Each lattice vertex is
    projected once per view; a triangle whose box holds no pixel centre (most of
    them on a fine grid) is culled from its corners' projections before any
    per-triangle set-up.
    """
    b, h, w = len(cameras), cameras.height, cameras.width
    mats = cameras.full_matrix().to(hf.y.dtype)
    if zbuf is None:
        zbuf = new_zbuffer(b, h, w, hf.y.device)
    n = hf.n
    rows = max(1, triangles_per_block // max(1, 2 * n * b))
    for r0 in range(0, n, rows):
        r1 = min(n, r0 + rows)
        clip = lattice_clip(hf, mats, r0, r1)  # (B, R+1, n+1, 3)
        keep = _grid_keep(clip, h, w)  # (B, R, n, 2)
        idx = keep.view(-1).nonzero()[:, 0]
        if idx.numel() == 0:
            continue
        half = idx % 2
        q = idx // 2
        j = q % n
        rest = q // n
        i = rest % (r1 - r0)
        view = rest // (r1 - r0)
        cf = clip.reshape(-1, 3)
        base = (view * (r1 - r0 + 1) + i) * (n + 1) + j  # v00 of the quad in the block's lattice
        v00, v01, v10, v11 = cf[base], cf[base + 1], cf[base + n + 1], cf[base + n + 2]
        h1 = (half == 1)[:, None]
        tri = torch.stack([torch.where(h1, v01, v00), torch.where(h1, v11, v01), v10], 1)
        tid = 2 * ((i + r0) * n + j) + half
        rasterize_triangles(tri, view, tid, h, w, zbuf)
    return zbuf


@maybe_compiled
def _grid_keep(clip: torch.Tensor, h: int, w: int) -> torch.Tensor:
    """``(B, R, n, 2)`` bool: the triangle may cover a pixel centre (its box holds one, by the
    same :func:`_pixel_box` the set-up uses, or it crosses the near plane and is left to the
    exact test)."""
    x, y, ww = clip.unbind(-1)
    front = ww >= NEAR
    ws = torch.where(front, ww, torch.ones_like(ww))
    qx, qy = x / ws, y / ws
    lattice = (slice(None, -1), slice(None, -1)), (slice(None, -1), slice(1, None)), \
        (slice(1, None), slice(None, -1)), (slice(1, None), slice(1, None))
    v00, v01, v10, v11 = [(qx[:, a, b], qy[:, a, b], front[:, a, b]) for a, b in lattice]
    keeps = []
    for corners in ((v00, v01, v10), (v01, v11, v10)):  # the two triangles of each quad (see grid.py)
        (x0, y0, f0), (x1, y1, f1), (x2, y2, f2) = corners
        _, nr, _, nc = _pixel_box(torch.minimum(torch.minimum(x0, x1), x2), torch.maximum(torch.maximum(x0, x1), x2),
                                  torch.minimum(torch.minimum(y0, y1), y2), torch.maximum(torch.maximum(y0, y1), y2),
                                  h, w)
        keeps.append(torch.where(f0 & f1 & f2, (nr > 0) & (nc > 0), f0 | f1 | f2))
    return torch.stack(keeps, -1)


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
    xs, ys = pixel_centre_ndc(torch.arange(w, device=verts.device), torch.arange(h, device=verts.device), w, h,
                              verts.dtype)
    lam, depth = barycentrics(tri, xs.view(1, 1, w).expand(b, h, w), ys.view(1, h, 1).expand(b, h, w))
    m = mask[..., None]
    return Fragments(tid, torch.where(m, lam, torch.zeros_like(lam)), torch.where(mask, depth, torch.zeros_like(depth)),
                     mask)
