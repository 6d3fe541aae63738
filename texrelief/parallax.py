"""Parallax mapping on the flat surface (SCENE.md, "Parallax mapping").

All functions take ``uv (..., 2)``, the tangent-space view vector
``v_t (..., 3)`` (unit, from the point to the eye), ``height``, a callable
that fetches the height map at ``uv (..., 2)`` -> ``(..., 1)`` (bilinear,
repeat: a :class:`~texrelief.sampling.PointSampler`) and ``scale``, the world
height of ``h = 1``: a number, or a tensor ``(..., 1)`` of each ray's (views
of their own height scale in one call, :func:`texrelief.render.render`'s
``view_height_scales``); they return the shifted ``uv' (..., 2)``. The relief rises above
the base plane: a relief of world height ``H`` seen along the ray meets the
base shifted by ``H * v_t.xy / v_t.z`` world units, ``/ 2`` in uv.
"""
from __future__ import annotations

from typing import Callable

import torch

from . import _compile
from ._compile import maybe_compiled
from .sampling import _offset_grid
from .shading import normalize3, stack_last, take_rows

HeightFetch = Callable[[torch.Tensor], torch.Tensor]

MODES = ("none", "offset", "offset_limited", "steep", "occlusion", "relief")
RELIEF_BISECTIONS = 8
_MIN_VZ = 1e-6
#: a ray sample counts as a hit up to this many ulps (of the dtype) of the height scale above the
#: surface: bilinear weights that sum to 1 - 1 ulp must not turn a plateau at h = 1 (exact in a
#: texture unit's lerps) into a miss at k = 0
_HIT_ULPS = 4
#: the march looks at its working set every this many layers and drops the rays that have hit
#: once they are at least this fraction of it (see :func:`march`; the shadow march too)
COMPACT_EVERY = 4
COMPACT_FRACTION = 0.5


def tangent_view(eye: torch.Tensor, position: torch.Tensor) -> torch.Tensor:
    """``v_t = (v.T, v.B, v.N)`` with T = +x, B = -z, N = +y; ``v = normalize(eye - p)``.

    Args:
        eye: camera positions broadcastable to ``position (..., 3)`` world points.
    """
    v = normalize3(eye - position)
    return stack_last([v[..., 0], -v[..., 2], v[..., 1]])


def _per_height(v_t: torch.Tensor) -> torch.Tensor:
    """uv shift per unit of world height: ``v_t.xy / (2 v_t.z)`` (v_z kept away from 0)."""
    vz = v_t[..., 2:3]
    vz = torch.where(vz.abs() < _MIN_VZ, torch.full_like(vz, _MIN_VZ) * torch.where(vz < 0, -1.0, 1.0), vz)
    return v_t[..., :2] / (2 * vz)


def offset(uv, v_t, height: HeightFetch, scale, divide: bool = True) -> torch.Tensor:
    """Report eq. 7: ``uv + s h(uv) v_t.xy / (2 v_t.z)``; ``divide=False`` drops the ``/ v_t.z``."""
    h = height(uv)  # (..., 1)
    d = _per_height(v_t) if divide else v_t[..., :2] / 2
    return uv + scale * h * d


def march(uv, v_t, height: HeightFetch, scale, layers: int, refine: str = "none",
          min_layers: int | None = None) -> torch.Tensor:
    """Steep (``refine='none'``), occlusion (``'linear'``) and relief (``'bisect'``) parallax.

    The ray is sampled at heights ``H_k = s (1 - k / n)``, k = 0..n, at
    ``uv_k = uv + H_k d`` with ``d = v_t.xy / (2 v_t.z)``; the first k where
    ``H_k <= s h(uv_k)`` is the hit (k = n, the base, always hits; a hit at
    k = 0 is kept as is). Fixed-count masked iterations keep the batch vectorised; with a
    fetch that can be subset (a :class:`~texrelief.sampling.PointSampler`, no autograd), the rays
    that have hit leave the working set (every :data:`COMPACT_EVERY` layers, once they are
    :data:`COMPACT_FRACTION` of it; exact: a hit's records are final), so the cost follows the
    rays still marching.

    ``min_layers`` (< ``layers``) makes n a per-pixel count adapting to the view angle
    (Tatarchuk): ``n = round(layers + (min_layers - layers) |v_t.z|)``; the loop still runs
    up to ``layers`` samples, each pixel forced to hit at its own k = n, and stops once every
    pixel has hit.
    """
    d = _per_height(v_t)
    n = int(layers)
    per_pixel = min_layers is not None and int(min_layers) < n
    n_px = None
    if per_pixel:  # (..., 1) layer count of each pixel, as a float (exact small integers)
        n_px = torch.round(n + (int(min_layers) - n) * v_t[..., 2:3].detach().abs().clamp(max=1))
    # (_HIT_ULPS eps is a power of two: the tolerance of a scale rounded to the dtype is the same
    # whether the product is taken in float64 (a number) or in the dtype (a tensor of each ray's))
    tol = _HIT_ULPS * torch.finfo(uv.dtype).eps * (scale.detach() if isinstance(scale, torch.Tensor) else scale)
    per_ray = isinstance(scale, torch.Tensor) and scale.dim() > 0  # each ray's scale (and tolerance)
    # The rays still marching: finished ones are dropped from the working set now and then
    # ("compaction"; exact, a hit's records are final), so the work follows the rays left, as
    # the per-pixel loop of a shader does. Only for samplers that can be subset, without autograd.
    compact = hasattr(height, "subset") and uv.dim() == 2 and not _wants_grad(uv, v_t, scale, height)
    idx = None  # rows of the working set (None: all)
    records = None  # the full-size records, once the working set has shrunk
    w_uv, w_d, w_n, w_height = uv, d, n_px, height
    found = torch.zeros(uv.shape[:-1] + (1,), dtype=uv.dtype, device=uv.device)  # 1 once hit (a float flag)
    # records of the first hit, one row per ray: ray height H_k at the hit, the gap above it
    # (H_{k-1} - s h(uv_{k-1})) and the gap at it (<= 0); and whether the hit is at k = 0 (first)
    w_h, w_gp, w_gh = torch.zeros_like(found), torch.zeros_like(found), torch.zeros_like(found)
    gap_prev = torch.zeros_like(found)
    # a fetch that takes its coordinates from elsewhere gets each next sample's from the call that
    # records this one (one compiled call a sample instead of two)
    ahead = hasattr(height, "at_grid")
    grid = None  # the coordinates of sample k, when the previous call computed them

    def ray_height(k, w_n, w_scale):
        if per_pixel:
            return w_scale * (1.0 - k / w_n).clamp(min=0)
        # a 0-d tensor: torch.compile would specialise on a Python float, once per layer
        return torch.full((), 1.0 - k / n, dtype=uv.dtype, device=uv.device) * w_scale

    # (the hit test's, every layer; each ray's, subset with the working set)
    r_scale, r_tol = _compile.graph_scalars((scale, tol), uv.dtype, uv.device)
    hk = ray_height(0, w_n, r_scale)
    for k in range(n + 1):
        if grid is not None:
            surf = w_height.at_grid(w_uv, grid)
        else:
            at_offset = getattr(w_height, "at_offset", None)
            surf = at_offset(w_uv, hk, w_d) if at_offset is not None else w_height(w_uv + hk * w_d)
        force = (k >= w_n).to(uv.dtype) if per_pixel else None
        # the next sample's coordinates too, unless the working set may shrink before it
        shrinks = compact and k % COMPACT_EVERY == COMPACT_EVERY - 1
        hk_next = ray_height(k + 1, w_n, r_scale) if k < n else None
        nxt = (w_uv, w_d, hk_next, w_height.pm.h, w_height.pm.w) if ahead and k < n and not shrinks else None
        gap, new, found, w_h, w_gp, w_gh, grid = _record_hit(hk, surf, r_scale, r_tol, k == n, force, found, w_h,
                                                             gap_prev, w_gp, w_gh, nxt)
        hk = hk_next
        if k == 0:
            first = new > 0
        gap_prev = gap
        if not compact:
            if k % 8 == 7 and bool(found.all()):
                break
            continue
        if k == n or k % COMPACT_EVERY != COMPACT_EVERY - 1:
            continue
        done = int(found.sum())
        if done == found.shape[0]:
            break
        if done >= COMPACT_FRACTION * found.shape[0]:  # enough of the working set has hit
            records = write_back(idx, records, (w_h, w_gp, w_gh))
            keep = (found[:, 0] == 0).nonzero()[:, 0]
            idx = keep if idx is None else idx.index_select(0, keep)
            w_uv, w_d, gap_prev, w_h, w_gp, w_gh, found = (
                take_rows(t, keep) for t in (w_uv, w_d, gap_prev, w_h, w_gp, w_gh, found))
            w_n = None if w_n is None else w_n.index_select(0, keep)
            if per_ray:
                r_scale, r_tol = take_rows(r_scale, keep), take_rows(r_tol, keep)
            w_height = height.subset(idx)
            hk = ray_height(k + 1, w_n, r_scale)
    h_hit, gap_at_prev, gap_at_hit = write_back(idx, records, (w_h, w_gp, w_gh))
    if refine == "none":
        return uv + h_hit * d
    # the layer's height in the dtype, as a shader's float uniform divides it (a number was divided in
    # float64 and then rounded, up to an ulp away; a tensor of each ray's scale divides in the dtype)
    s_t = scale if isinstance(scale, torch.Tensor) else torch.tensor(scale, dtype=uv.dtype, device=uv.device)
    step = s_t / n_px if per_pixel else s_t / n
    h_above = h_hit + step
    if refine == "linear":
        denom = gap_at_prev - gap_at_hit
        t = torch.where(denom > 0, gap_at_prev / torch.where(denom > 0, denom, torch.ones_like(denom)),
                        torch.ones_like(denom))
        hstar = h_above + t * (h_hit - h_above)
    elif refine == "bisect":
        lo, hi = h_above, h_hit  # lo above the surface, hi on or below it
        for _ in range(RELIEF_BISECTIONS):
            mid = 0.5 * (lo + hi)
            below = (mid <= scale * height(uv + mid * d) + tol).to(mid.dtype)
            hi = torch.lerp(hi, mid, below)  # a select (below is 0 or 1), cheaper than torch.where
            lo = torch.lerp(mid, lo, below)
        hstar = 0.5 * (lo + hi)
        if _wants_grad(uv, v_t, scale, height):
            hstar = _implicit_gradient(hstar, lo, hi, uv, d, height, scale)
    else:
        raise ValueError(f"march(): unknown refine {refine!r}")
    hstar = torch.where(first, h_hit, hstar)
    return uv + hstar * d


def write_back(idx, full, part):
    """The full-size records with the working set's ``part`` written into their rows ``idx``
    (``idx`` None: the working set is every row, and ``part`` is the full-size records). The
    compacting marches share it: this one and :mod:`texrelief.shadows`'."""
    if idx is None:
        return part
    for f, p in zip(full, part):
        f.index_copy_(0, idx, p)
    return full


@maybe_compiled
def _record_hit(hk, surf, scale, tol, last: bool, force, found, h_hit, gap_prev, gap_at_prev, gap_at_hit,
                nxt=None):
    """One sample of the march: the gap ``H_k - s h``, the hit test (forced at the base, or where
    ``force`` is 1), and the records of the first hit. Flags are 0 / 1 floats: each record is
    written once by adding ``new * value`` (exact, values finite; ~10x cheaper than torch.where
    on CPUs), and compiled, no bool tensor is stored (Inductor's CPU bool stores are ~10x slower
    than eager's). With ``nxt = (uv, d, H_{k+1}, map h, map w)`` also the lookup coordinates of
    the next sample, for :meth:`~texrelief.sampling.PointSampler.at_grid` (else None). ``scale``
    and ``tol`` are floats (or tensors), compiled 0-d tensors (:func:`~texrelief._compile.graph_scalars`)."""
    grid = None
    if nxt is not None:
        n_uv, n_d, n_hk, mh, mw = nxt
        grid = _offset_grid.eager(n_uv, n_hk, n_d, mh, mw)
    gap = hk - scale * surf
    if last:
        hit = torch.ones_like(found)
    else:
        hit = (gap <= tol).to(found.dtype)
        if force is not None:
            hit = torch.maximum(hit, force)
    new = hit * (1 - found)
    h_hit = h_hit + new * hk
    gap_at_prev = torch.addcmul(gap_at_prev, new, gap_prev)
    gap_at_hit = torch.addcmul(gap_at_hit, new, gap)
    return gap, new, torch.maximum(found, hit), h_hit, gap_at_prev, gap_at_hit, grid


def _wants_grad(uv, v_t, scale, height) -> bool:
    if not torch.is_grad_enabled():
        return False
    return bool(uv.requires_grad or v_t.requires_grad or getattr(height, "requires_grad", False)
                or (isinstance(scale, torch.Tensor) and scale.requires_grad))


def _implicit_gradient(hstar, lo, hi, uv, d, height, scale):
    """The same value, with the gradient of the true root of ``f(H) = H - s h(uv + H d)``.

    Bisection's midpoint does not move with h, so it has no gradient; the implicit
    function theorem gives ``dH/dtheta = -(df/dtheta) / f'(H)``, with ``f'`` the secant
    over the final bracket. ``H + (g - g.detach())`` keeps the value and carries it.
    """
    h0 = hstar.detach()
    with torch.no_grad():
        flo = lo - scale * height(uv + lo * d)
        fhi = hi - scale * height(uv + hi * d)
        span = hi - lo
        slope = torch.where(span.abs() > 0, (fhi - flo) / torch.where(span.abs() > 0, span, torch.ones_like(span)),
                            torch.ones_like(span))
        slope = torch.where(slope.abs() > 1e-12, slope, torch.ones_like(slope))
    f = h0 - scale * height(uv + h0 * d)
    g = -f / slope
    return h0 + (g - g.detach())


def parallax_uv(mode: str, uv, v_t, height: HeightFetch, scale, layers: int = 32,
                min_layers: int | None = None) -> torch.Tensor:
    """Dispatch on the SCENE.md ``parallax.mode`` (``min_layers``: see :func:`march`)."""
    if mode == "none":
        return uv
    if mode == "offset":
        return offset(uv, v_t, height, scale, divide=True)
    if mode == "offset_limited":
        return offset(uv, v_t, height, scale, divide=False)
    if mode == "steep":
        return march(uv, v_t, height, scale, layers, "none", min_layers)
    if mode == "occlusion":
        return march(uv, v_t, height, scale, layers, "linear", min_layers)
    if mode == "relief":
        return march(uv, v_t, height, scale, layers, "bisect", min_layers)
    raise ValueError(f"parallax mode: expected one of {', '.join(MODES)}, got {mode!r}")


def inside_unit_square(uv: torch.Tensor) -> torch.Tensor:
    """``(...)`` bool: ``uv'`` lies in [0, 1]^2 (kept by ``discard``). Column by column: ``all(-1)``
    over a planar ``(N, 2)`` is a strided reduction, ~1.6x slower."""
    u, v = uv[..., 0], uv[..., 1]
    return (u >= 0) & (u <= 1) & (v >= 0) & (v <= 1)
