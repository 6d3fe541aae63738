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

from . import _compile
from ._compile import maybe_compiled
from .cameras import NEAR, pixel_centre_ndc
from .grid import Heightfield
from .shading import normalize3, stack_last
from .raster import EMPTY, floordiv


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

    #: channels of each buffer (0: a ``(B, H, W)`` buffer) and its dtype, None: the surface's
    CHANNELS = {"mask": (0, torch.bool), "depth": (0, None), "position": (3, None), "uv": (2, None),
                "normal": (3, None), "tri_id": (0, torch.int64), "bary": (3, None)}

    @staticmethod
    def empty(b: int, h: int, w: int, dtype, device) -> dict:
        """Uninitialised buffers of B views, by name, to fill with :meth:`from_surface` (``dest``)."""
        return {k: GBuffer._new(k, b, h, w, dtype, device) for k in GBuffer.CHANNELS}

    @staticmethod
    def _new(name: str, b: int, h: int, w: int, dtype, device) -> torch.Tensor:
        """Buffer ``name`` of B views, uninitialised (``dtype``: the surface's, where the buffer's own is None)."""
        c, t = GBuffer.CHANNELS[name]
        return torch.empty((b, h, w) + ((c,) if c else ()), dtype=t or dtype, device=device)

    @staticmethod
    def from_surface(s: Surface, dest: dict | None = None) -> "GBuffer":
        """The G-buffer of a surface's drawn pixels (0, -1 for ``tri_id``, where none is drawn),
        written into the tensors of ``dest`` (:meth:`empty`'s) when given: each buffer filled, then
        each channel of the drawn pixels scattered (a write per value, as the images are)."""
        b, h, w = s.shape
        dev = s.depth.device
        dest = dest or {}
        at = {}

        def img(name, v, fill=0):
            c = GBuffer.CHANNELS[name][0]
            out = dest.get(name)
            if out is None:
                out = GBuffer._new(name, b, h, w, s.depth.dtype, dev)
            out.fill_(fill)
            flat = out.view(-1)
            if not c:
                flat.scatter_(0, s.index, v)
                return out
            if c not in at:
                at[c] = s.index * c  # channel k of pixel p: p c + k
            for k in range(c):
                flat[k:].scatter_(0, at[c], v[:, k])
            return out

        return GBuffer(mask=img("mask", torch.ones_like(s.index, dtype=torch.bool), False), depth=img("depth", s.depth),
                       position=img("position", s.position), uv=img("uv", s.uv), normal=img("normal", s.normal),
                       tri_id=img("tri_id", s.tri_id, -1), bary=img("bary", s.bary))


def per_pixel(table: torch.Tensor, counts: list, view: torch.Tensor | None = None) -> torch.Tensor:
    """``table (B, C)`` repeated over each view's pixels: ``(N, C)``, a view of planar storage.

    The drawn pixels are sorted by view, so on a CPU this is B contiguous runs (no per-pixel
    gather). Off the CPU, given ``view (N,)`` (each pixel's view), it is one gather instead: B
    copies are B kernels, each a few microseconds of launch (a 256-view call made 1,536 of them).
    """
    if view is not None and table.device.type != "cpu":
        return table.t().index_select(1, view).t()
    runs = [table[i, :, None].expand(-1, k) for i, k in enumerate(counts) if k]
    return (torch.cat(runs, 1) if runs else table.new_zeros(table.shape[1], 0)).t()


def grid_surface(hf: Heightfield, vnormals: torch.Tensor | None, cams, zbuf: torch.Tensor,
                 derivatives: bool = False, lazy_normals: bool = False) -> Surface:
    """The drawn pixels of the grid and their attributes.

    Args:
        hf: the grid (``hf.y`` with M = 1 or B elements).
        vnormals: ``(M, n+1, n+1, 3)`` vertex normals, or None (normals +y).
        cams: the B cameras the z-buffer was drawn for.
        zbuf: ``(B * H * W,)`` from :func:`texrelief.raster.rasterize_grid`.
        derivatives: also give the analytic uv derivatives per pixel step.
        lazy_normals: (a lazy ``hf``, ``vnormals`` None) the vertex normals computed at the drawn
            triangles' corners (:meth:`~texrelief.grid.Heightfield.corner_normals`).

    The ``(N, C)`` attributes are views of planar ``(C, N)`` storage (torch's CPU kernels
    vectorise along the innermost dimension only; elementwise ops keep that layout).
    """
    b, h, w = len(cams), cams.height, cams.width
    dt = hf.dtype
    # a 1-D nonzero of bytes (about half the cost of the 3-D nonzero of bools), then view, row, column
    index = (zbuf != EMPTY).view(torch.uint8).nonzero()[:, 0]
    view = floordiv(index, h * w)
    key = zbuf.index_select(0, index)
    counts = torch.bincount(view, minlength=b).tolist()
    cams = cams.to(dtype=dt)
    right, up, back = cams.basis()
    ty = torch.tan(torch.deg2rad(cams.fov_y) / 2)
    tx = ty * (w / h)
    # per-view constants, one row each, repeated over the view's pixels (contiguous runs: no gather)
    per_view = torch.cat([cams.eye, tx[:, None] * right, ty[:, None] * up, -back], 1)
    drawn_views = [v for v, k in enumerate(counts) if k]
    by_view = _compile.enabled()
    if by_view:
        # compiled, the (12, B) table goes in and the pass gathers each pixel's constants in its own
        # loop: not 48 bytes a pixel written here and read back there
        pv = per_view.t().contiguous()
    elif len(drawn_views) == 1:
        # eager, pixels of one view (a large view's chunk): its constants broadcast, not copied to
        # every pixel (12 floats a pixel)
        pv = per_view[drawn_views[0], :, None].expand(-1, index.numel())
    else:
        pv = per_pixel(per_view, counts, view).t()
    vn = None if vnormals is None else vnormals.reshape(-1, 3)
    dx, dy = cams.pixel_offset
    # the two halves of the keys: triangle id and the rasterizer's depth bits
    tid, zbits = key & 0xFFFFFFFF, key >> 32
    del key
    yc = vc = None
    if hf.lazy:  # no stored heights: sampled at the drawn triangles' corners (v00, v01, v10, v11)
        q = tid >> 1
        i = q // hf.n
        j = q - i * hf.n
        yc = hf.corners(i, j, counts)
        if lazy_normals:  # the triangle's corners: (v00, v01, v10) or (v01, v11, v10)
            cn = hf.corner_normals(i, j, counts)
            odd = (tid & 1).bool()[:, None]
            vc = torch.stack([torch.where(odd, cn[1], cn[0]), torch.where(odd, cn[3], cn[1]), cn[2]])
            del cn, odd
        del q, i, j  # (not held through the surface pass)
    if _compile.int32_on_cpu(zbuf.device, zbuf.numel(), hf.num_vertices, 2 * hf.n * hf.n):  # compiled, CPU: int32
        index, view, tid, zbits = (x.to(torch.int32) for x in (index, view, tid, zbits))
    yf = None if hf.lazy else hf.y.reshape(-1)
    tid, t, pos, uv, bary, nrm, dx_, dy_ = _surface(index, tid, zbits, view, pv, yf, vn, hf.n,
                                                    hf.views > 1, h, w, float(dx), float(dy), derivatives, yc, vc,
                                                    by_view)
    index, view, tid = index.long(), view.long(), tid.long()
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
def _surface(index, tid, zbits, view, pv, yf, vn, n: int, per_view: bool, h: int, w: int,
             dx: float = 0.0, dy: float = 0.0, derivatives: bool = False, yc=None, vc=None, pv_by_view: bool = False):
    """Ray/triangle-plane intersection and the attributes of each drawn pixel (see the module docstring).

    ``index, view (N,)``: the pixels' flat index into ``(B, H, W)`` and their view; ``tid, zbits
    (N,)``: the halves of their z-buffer keys, triangle id and float32 depth bits (int64 all, or
    int32 all). ``pv (12, N)``: per pixel, its view's eye, right * tan(fov_x / 2), up * tan(fov_y / 2)
    and forward (with ``pv_by_view``, ``(12, B)``, those of each view, gathered here). Heights: gathered from ``yf``, the flat lattice(s), or (``yf`` None, a lazy
    heightfield) given, ``yc (4, N)``, at the quad's corners v00, v01, v10, v11. Vertex normals:
    gathered from ``vn (V, 3)``, or given at the triangle's three corners, ``vc (3, N, 3)``.
    """
    dt = pv.dtype
    if pv_by_view:  # pv is the (12, B) table of the views
        pv = pv.index_select(1, view)
    p_in_view = index - view * (h * w)
    r = floordiv(p_in_view, w)  # (compiled: through float64, see raster.floordiv)
    c = p_in_view - r * w
    xn, yn = pixel_centre_ndc(c, r, w, h, dt, dx, dy)
    ex, ey, ez = pv[0], pv[1], pv[2]
    # pixel ray, of unit length along the view axis
    ray = [pv[9 + k] + xn * pv[3 + k] + yn * pv[6 + k] for k in range(3)]
    # eager, each temporary is freed once used: a large view's pixels make this pass the render's
    # peak (the 10000x10000 grid's 112k drawn pixels, ~330 bytes each with every one kept: 37 MB,
    # 28 freed so). Compiled, not: the dels made the compiled pass 1.9x slower
    eager = not torch.compiler.is_compiling()
    if eager:
        del p_in_view, r, c, xn, yn
    q = tid >> 1
    odd = tid & 1
    half1 = odd.to(dt)  # 1.0 on the second triangle of the quad: selects with lerp (torch.where is ~10x slower)
    i = floordiv(q, n)
    j = q - i * n
    base = i * (n + 1) + j
    if per_view:
        base = base + view * ((n + 1) * (n + 1))
    if yc is not None:
        y00, y01, y10, y11 = yc[0], yc[1], yc[2], yc[3]
    else:
        y00, y01 = yf.index_select(0, base), yf.index_select(0, base + 1)
        y10, y11 = yf.index_select(0, base + (n + 1)), yf.index_select(0, base + (n + 2))
    d = 2.0 / n
    x0 = j.to(dt) * d - 1
    z0 = i.to(dt) * d - 1
    if eager:
        del q, i, j
    # upward plane normal of triangle (v00, v01, v10) or (v01, v11, v10), and one of its corners
    nx = torch.lerp(y00 - y01, y10 - y11, half1) * d
    nz = torch.lerp(y00 - y10, y01 - y11, half1) * d
    px = x0 + half1 * d
    py = torch.lerp(y00, y01, half1)
    if eager:
        del y00, y01, y10, y11
    num = (px - ex) * nx + (py - ey) * (d * d) + (z0 - ez) * nz
    if eager:
        del px, py
    den = ray[0] * nx + ray[1] * (d * d) + ray[2] * nz
    ok = (den.abs() > 1e-30).to(dt)
    den_s = torch.lerp(torch.ones_like(den), den, ok)
    zdepth = zbits.to(torch.int32).view(torch.float32).to(dt)  # the rasterizer's depth (edge-on fallback)
    t = torch.lerp(zdepth, num / den_s, ok)
    if eager:
        del zdepth, num, den, ok
    p = [ex + t * ray[0], ey + t * ray[1], ez + t * ray[2]]
    pos = stack_last(p)
    uv = stack_last([(p[0] + 1) * 0.5, (1 - p[2]) * 0.5])
    fx = (p[0] - x0) / d
    fz = (p[2] - z0) / d
    # barycentrics in the triangle's corner order: (v00, v01, v10) or (v01, v11, v10)
    b0 = torch.lerp(1 - fx - fz, 1 - fz, half1)
    b1 = torch.lerp(fx, fx + fz - 1, half1)
    b2 = torch.lerp(fz, 1 - fx, half1)
    bary = stack_last([b0, b1, b2])
    if vc is not None:
        nrm = normalize3(b0[:, None] * vc[0] + b1[:, None] * vc[1] + b2[:, None] * vc[2])
    elif vn is None:
        nrm = stack_last([torch.zeros_like(t), torch.ones_like(t), torch.zeros_like(t)])
    else:
        c0 = base + odd
        c1 = base + 1 + odd * (n + 1)
        c2 = base + n + 1
        nrm = normalize3(b0[:, None] * vn.index_select(0, c0) + b1[:, None] * vn.index_select(0, c1)
                         + b2[:, None] * vn.index_select(0, c2))
    duv_dx = duv_dy = None
    if derivatives:  # d P / d pixel on the plane: t (d ray - ray (d ray . n) / (ray . n)), uv = (x + 1, 1 - z) / 2
        out = []
        for step, col in ((2.0 / w, 3), (-2.0 / h, 6)):
            dr = [step * pv[col + k] for k in range(3)]
            dot = (dr[0] * nx + dr[1] * (d * d) + dr[2] * nz) / den_s
            out.append(stack_last([t * (dr[0] - ray[0] * dot) * 0.5, -(t * (dr[2] - ray[2] * dot)) * 0.5]))
        duv_dx, duv_dy = out
    return tid, t, pos, uv, bary, nrm, duv_dx, duv_dy
