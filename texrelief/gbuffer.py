"""From the z-buffer to surface attributes: :class:`Surface` (drawn pixels) and :class:`GBuffer`.

Deferred shading works on the drawn pixels only (SCENE.md, "Buffers"). For
the grid every attribute follows from the drawn triangle and the pixel's ray:
the point is the intersection of the pixel-centre ray with the triangle's
plane, which *is* the perspective-correct interpolation (the barycentrics of
that point are those OpenGL interpolates varyings with); uv is an affine
function of the point's x and z; barycentrics come from the point's position
in the quad's xz footprint.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from ._compile import maybe_compiled
from .cameras import NEAR, pixel_centre_ndc
from .grid import Heightfield
from .shading import normalize3
from .raster import EMPTY


@dataclass(frozen=True)
class Surface:
    """The drawn pixels of a chunk of B views, flattened and sorted by view.

    Attributes:
        index: ``(N,)`` int64 flat pixel index into ``(B, H, W)``.
        view: ``(N,)`` int64 view of each pixel.
        counts: pixels per view (a list of B ints).
        tri_id: ``(N,)`` int64 triangle drawn.
        depth: ``(N,)`` eye-space distance along the view axis.
        position: ``(N, 3)`` world point.
        uv: ``(N, 2)`` perspective-correct texture coordinates.
        normal: ``(N, 3)`` unit interpolated vertex normal (+y for a flat grid or when not needed).
        bary: ``(N, 3)`` barycentrics of the point in the triangle's corners (see :mod:`texrelief.grid`).
        shape: ``(B, H, W)``.
        duv_dx, duv_dy: ``(N, 2)`` uv change per pixel step right / down (analytic, on the
            triangle's plane), when asked for (mipmap filtering); else None.
    """

    index: torch.Tensor
    view: torch.Tensor
    counts: list
    tri_id: torch.Tensor
    depth: torch.Tensor
    position: torch.Tensor
    uv: torch.Tensor
    normal: torch.Tensor
    bary: torch.Tensor
    shape: tuple
    duv_dx: torch.Tensor | None = None
    duv_dy: torch.Tensor | None = None


@dataclass(frozen=True)
class GBuffer:
    """Per-pixel surface attributes of B views, channels-last (before parallax).

    Attributes:
        mask: ``(B, H, W)`` bool, the surface is drawn.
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

    @staticmethod
    def from_surface(s: Surface) -> "GBuffer":
        b, h, w = s.shape
        dev = s.depth.device

        def img(v, c=None, fill=0):
            shape = (b * h * w,) if c is None else (b * h * w, c)
            out = torch.full(shape, fill, dtype=v.dtype, device=dev)
            out[s.index] = v
            return out.view(b, h, w) if c is None else out.view(b, h, w, c)

        mask = torch.zeros(b * h * w, dtype=torch.bool, device=dev)
        mask[s.index] = True
        return GBuffer(mask=mask.view(b, h, w), depth=img(s.depth), position=img(s.position, 3), uv=img(s.uv, 2),
                       normal=img(s.normal, 3), tri_id=img(s.tri_id, fill=-1), bary=img(s.bary, 3))


def grid_surface(hf: Heightfield, vnormals: torch.Tensor | None, cams, zbuf: torch.Tensor,
                 derivatives: bool = False) -> Surface:
    """The drawn pixels of the grid and their attributes.

    Args:
        hf: the grid (``hf.y`` with M = 1 or B elements).
        vnormals: ``(M, n+1, n+1, 3)`` vertex normals, or None (normals +y).
        cams: the B cameras the z-buffer was drawn for.
        zbuf: ``(B * H * W,)`` from :func:`texrelief.raster.rasterize_grid`.
        derivatives: also give the analytic uv derivatives per pixel step.
    """
    b, h, w = len(cams), cams.height, cams.width
    dt = hf.y.dtype
    vrc = (zbuf.view(b, h, w) != EMPTY).nonzero()  # (N, 3): view, row, column (no integer divisions)
    view, r, c = vrc.unbind(1)
    index = (view * h + r) * w + c
    key = zbuf[index]
    counts = torch.bincount(view, minlength=b).tolist()
    cams = cams.to(dtype=dt)
    right, up, back = cams.basis()
    ty = torch.tan(torch.deg2rad(cams.fov_y) / 2)
    vn = None if vnormals is None else vnormals.reshape(-1, 3)
    dx, dy = cams.pixel_offset
    tid, t, pos, uv, bary, nrm, dx_, dy_ = _surface(r, c, key, view, cams.eye, right, up, back, ty,
                                                    hf.y.reshape(-1), vn, hf.n, hf.y.shape[0] > 1, h, w,
                                                    float(dx), float(dy), derivatives)
    # A pixel whose ray lies in its triangle's plane (the eye exactly on the surface, the triangle seen
    # edge-on) has no intersection: the plane solve gives t = 0, the eye itself, where the rasterizer's
    # rounding had let a depth >= near through. OpenGL draws nothing there (zero area): drop it.
    ok = t > 0.5 * NEAR
    if not bool(ok.all()):
        index, view, tid, t, pos, uv, bary, nrm = (x[ok] for x in (index, view, tid, t, pos, uv, bary, nrm))
        dx_, dy_ = (None if x is None else x[ok] for x in (dx_, dy_))
        counts = torch.bincount(view, minlength=b).tolist()
    return Surface(index=index, view=view, counts=counts, tri_id=tid, depth=t, position=pos, uv=uv, normal=nrm,
                   bary=bary, shape=(b, h, w), duv_dx=dx_, duv_dy=dy_)


@maybe_compiled
def _surface(r, c, key, view, eye, right, up, back, ty, yf, vn, n: int, per_view: bool, h: int, w: int,
             dx: float = 0.0, dy: float = 0.0, derivatives: bool = False):
    """Ray/triangle-plane intersection and the attributes of each drawn pixel (see the module docstring)."""
    dt = yf.dtype
    tid = key & 0xFFFFFFFF
    xn, yn = pixel_centre_ndc(c, r, w, h, dt, dx, dy)
    # pixel ray, of unit length along the view axis
    ray = -back[view] + (xn * (ty * (w / h))[view])[:, None] * right[view] + (yn * ty[view])[:, None] * up[view]
    e = eye[view]
    q = tid >> 1
    half1 = (tid & 1) == 1
    i = q // n
    j = q - i * n
    m = view if per_view else torch.zeros_like(view)
    base = (m * (n + 1) + i) * (n + 1) + j
    y00, y01, y10, y11 = yf[base], yf[base + 1], yf[base + n + 1], yf[base + n + 2]
    d = 2.0 / n
    x0 = j.to(dt) * d - 1
    z0 = i.to(dt) * d - 1
    # upward plane normal of triangle (v00, v01, v10) or (v01, v11, v10), and one of its corners
    nx = torch.where(half1, y10 - y11, y00 - y01) * d
    nz = torch.where(half1, y01 - y11, y00 - y10) * d
    px = torch.where(half1, x0 + d, x0)
    py = torch.where(half1, y01, y00)
    num = (px - e[:, 0]) * nx + (py - e[:, 1]) * (d * d) + (z0 - e[:, 2]) * nz
    den = ray[:, 0] * nx + ray[:, 1] * (d * d) + ray[:, 2] * nz
    ok = den.abs() > 1e-30
    t = num / torch.where(ok, den, torch.ones_like(den))
    zdepth = (key >> 32).to(torch.int32).view(torch.float32).to(dt)  # the rasterizer's depth (edge-on fallback)
    t = torch.where(ok, t, zdepth)
    pos = e + t[:, None] * ray
    uv = torch.stack([(pos[:, 0] + 1) * 0.5, (1 - pos[:, 2]) * 0.5], -1)
    fx = (pos[:, 0] - x0) / d
    fz = (pos[:, 2] - z0) / d
    # barycentrics in the triangle's corner order: (v00, v01, v10) or (v01, v11, v10)
    bary = torch.where(half1[:, None], torch.stack([1 - fz, fx + fz - 1, 1 - fx], -1),
                       torch.stack([1 - fx - fz, fx, fz], -1))
    if vn is None:
        nrm = torch.zeros_like(pos)
        nrm[:, 1] = 1
    else:
        c0 = torch.where(half1, base + 1, base)
        c1 = torch.where(half1, base + n + 2, base + 1)
        c2 = base + n + 1
        nrm = normalize3(bary[:, 0:1] * vn[c0] + bary[:, 1:2] * vn[c1] + bary[:, 2:3] * vn[c2])
    duv_dx = duv_dy = None
    if derivatives:  # d P / d pixel on the plane: t (d ray - ray (d ray . n) / (ray . n)), uv = (x + 1, 1 - z) / 2
        tx = (ty * (w / h))[view]
        dr_x = (2.0 / w) * tx[:, None] * right[view]
        dr_y = -(2.0 / h) * ty[view][:, None] * up[view]
        nvec = torch.stack([nx, torch.full_like(nx, d * d), nz], -1)
        den_s = torch.where(ok, den, torch.ones_like(den))[:, None]
        out = []
        for dr in (dr_x, dr_y):
            dp = t[:, None] * (dr - ray * (dr * nvec).sum(-1, keepdim=True) / den_s)
            out.append(torch.stack([dp[:, 0] * 0.5, -dp[:, 2] * 0.5], -1))
        duv_dx, duv_dy = out
    return tid, t, pos, uv, bary, nrm, duv_dx, duv_dy
