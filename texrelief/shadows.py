"""Self-shadowing of the height field: hard and soft shadows of the relief (Tatarchuk 2006).

A shaded point of the relief is lit by a light when the segment from the point
toward the light stays above the height field until it leaves the top of the
relief. :func:`shadow_factor` marches that segment through the height map in
tangent space (T = +x, B = -z, N = +y of SCENE.md; a world vector ``l`` is
``(l.x, -l.z, l.y)`` there, see :func:`tangent_light`):

- ``l_t`` is the unit tangent-space vector from the point toward the light,
  ``H0`` the point's world height above the base plane, ``s`` the world height
  of ``h = 1``. At distance ``t`` (world units) along ``l_t`` the ray is at
  height ``H0 + t l_t.z`` over ``uv + t l_t.xy / 2`` (the square is 2 world
  units wide); it leaves the top of the relief at ``t_top = (s - H0) / l_t.z``.
- The ray is sampled at ``t_k = (k / n) t_top``, k = 1..n, with a sample
  count that grows as the light gets lower, ``n = round(lerp(layers / 4,
  layers, 1 - l_t.z))`` (at least 1). The batch stays vectorised: every point
  runs ``max(n)`` masked iterations, one height fetch each.
- The penetration of sample k is ``p_k = (s h(uv_k) - (H0 + t_k l_t.z)) / s``
  (in units of the relief height). Tatarchuk's soft shadow takes the largest
  penetration weighted by the closeness of the sample,
  ``P = max_k p_k (1 - k / n)`` over the samples under the surface, and the
  visibility is ``clamp(1 - P / softness, 0, 1)``; ``softness = 1`` is the
  published multiplier ``1 - P`` (Tatarchuk, "Practical parallax occlusion
  mapping with approximate soft shadows", ShaderX5 / SIGGRAPH 2006 course;
  the same formula as the common "parallax soft shadow multiplier"). Smaller
  values darken the shadows; ``softness = 0`` gives hard shadows, exactly 0
  when any sample is under the surface and 1 otherwise.
- A light at or below the base plane's horizon (``l_t.z <= 0``) gives 0.

Limitations: the light direction is taken at the point and held along the
ray (exact for a directional light, an approximation for a nearby point
light); the march sees only the height map, so on displaced geometry it
shadows against the bilinear height field, not the triangle mesh (pass the
height field's height at the point, not the mesh's, or the linearisation gap
shows as acne); past the square's border nothing casts a shadow (the ray does
not wrap round, although the maps do); a feature thinner than a
ray step can be missed (layers is the quality knob, as for the parallax
march).
"""
from __future__ import annotations

from typing import Callable

import torch

from . import _compile
from ._checks import TexreliefError
from ._compile import maybe_compiled
from .parallax import COMPACT_EVERY, COMPACT_FRACTION, inside_unit_square, write_back
from .shading import normalize3, stack_last, take_rows

__all__ = ["shadow_factor", "tangent_light"]

HeightFetch = Callable[[torch.Tensor], torch.Tensor]

#: a sample counts as under the surface beyond this many ulps (of the dtype) of the height scale, so
#: that a ray starting exactly on the surface (H0 = s h(uv)) is not shadowed by rounding
_UNDER_ULPS = 4


def tangent_light(kind: str, vector: torch.Tensor, position: torch.Tensor) -> torch.Tensor:
    """Tangent-space unit vector ``(..., 3)`` from ``position (..., 3)`` toward a light.

    Args:
        kind: ``point`` (``vector`` is the light's position) or ``directional``
            (``vector`` is the direction the light travels), as in ``Light.as_shading()``.
        vector: ``(3,)`` or broadcastable to ``position``.
        position: world points ``(..., 3)``.

    Returns:
        ``(l.x, -l.z, l.y)`` of the world unit vector ``l`` toward the light.

    Example:
        >>> tangent_light("point", torch.tensor([0.0, 2.0, 0.0]), torch.zeros(4, 3)).shape
        torch.Size([4, 3])
    """
    vec = torch.as_tensor(vector, dtype=position.dtype, device=position.device)
    if kind == "point":
        d = vec - position
    elif kind == "directional":
        d = (-vec).expand_as(position)
    else:
        raise TexreliefError(f"tangent_light(): kind must be point or directional, got {kind!r}")
    d = normalize3(d)
    return stack_last([d[..., 0], -d[..., 2], d[..., 1]])


def shadow_factor(uv: torch.Tensor, height_at_point: torch.Tensor, light_t: torch.Tensor, height_fetch: HeightFetch,
                  scale, layers: int = 32, softness: float = 1.0) -> torch.Tensor:
    """Visibility of the light from points on the relief, in [0, 1] (1 = lit).

    See the module docstring for the march and the soft-shadow formula.

    Args:
        uv: ``(N, 2)`` texture coordinates of the shaded points (uv' for the
            parallax modes).
        height_at_point: ``(N,)`` world height of each point above the base
            plane; pass the height field there, ``scale * h(uv)`` (for parallax,
            ``scale * h(uv')``), so that a point on a plateau is not shadowed by
            the plateau itself.
        light_t: ``(N, 3)`` tangent-space unit vector toward the light
            (:func:`tangent_light`); normalised again here.
        height_fetch: fetches ``h`` at ``uv (N, 2)`` -> ``(N, 1)`` in [0, 1],
            bilinear with repeat (a :class:`~texrelief.sampling.PointSampler`).
        scale: world height of ``h = 1`` (SCENE.md ``height_scale``): a number, or a tensor
            ``(N,)`` of each point's (views of their own height scale in one call).
        layers: ray samples at grazing light (a quarter of them straight above).
        softness: 0 for hard shadows; otherwise the weighted penetration (in
            units of the relief height) that makes the shadow fully dark
            (1 = Tatarchuk's multiplier).

    Returns:
        ``(N,)`` visibility in the dtype and on the device of ``uv``; hard
        shadows are exactly 0 or 1. Soft shadows are differentiable in the
        height map, uv, the point's height and the light direction.

    Example:
        >>> fetch = lambda p: torch.zeros(p.shape[0], 1)
        >>> light = torch.tensor([[0.6, 0.0, 0.8]]).expand(5, 3)
        >>> shadow_factor(torch.rand(5, 2), torch.zeros(5), light, fetch, scale=0.2)
        tensor([1., 1., 1., 1., 1.])
    """
    if uv.dim() != 2 or uv.shape[1] != 2:
        raise TexreliefError(f"shadow_factor(): expected uv (N, 2), got {tuple(uv.shape)}")
    n = uv.shape[0]
    if height_at_point.shape != (n,):
        raise TexreliefError(f"shadow_factor(): expected height_at_point ({n},), got {tuple(height_at_point.shape)}")
    if light_t.shape != (n, 3):
        raise TexreliefError(f"shadow_factor(): expected light_t ({n}, 3), got {tuple(light_t.shape)}")
    if isinstance(layers, bool) or not isinstance(layers, int) or layers < 1:
        raise TexreliefError(f"shadow_factor(): layers must be an integer >= 1, got {layers!r}")
    if not float(softness) >= 0:
        raise TexreliefError(f"shadow_factor(): softness must be >= 0, got {softness!r}")
    dt, dev = uv.dtype, uv.device
    if n == 0:
        return uv.new_zeros(0)
    lt = normalize3(light_t.to(dt))
    h0 = height_at_point.to(dt)
    per_ray = isinstance(scale, torch.Tensor) and scale.dim() > 0
    if per_ray:
        if scale.shape != (n,):
            raise TexreliefError(f"shadow_factor(): expected scale a number or ({n},), got {tuple(scale.shape)}")
        scale = scale.to(dt)
    lz = lt[:, 2]
    above = lz > 0
    lz_safe = torch.where(above, lz, torch.ones_like(lz))
    t_top = (scale - h0).clamp_min(0) / lz_safe                           # world distance to the top
    with torch.no_grad():  # the sample count is an integer: piecewise constant
        count = torch.floor(layers * (0.25 + 0.75 * (1 - lz.clamp(0, 1))) + 0.5).clamp(1, layers).to(torch.int64)
    nf = count.to(dt)
    step_uv = lt[:, :2] * (t_top / (2 * nf))[:, None]                     # uv step per sample
    step_h = t_top * lz / nf                                              # ray height step per sample
    # (_UNDER_ULPS eps is a power of two: the same tolerance of a number and of a tensor of it)
    tol = _UNDER_ULPS * torch.finfo(dt).eps * scale
    if per_ray:
        inv_scale = torch.where(scale > 0, scale.reciprocal(), torch.zeros_like(scale))
    elif isinstance(scale, torch.Tensor):
        inv_scale = 1.0 / scale if float(scale) > 0 else 0.0
    else:  # 1 / scale in the dtype, as a tensor of each point's scale (and a shader's float) computes it
        inv_scale = float(torch.tensor(float(scale), dtype=dt).reciprocal()) if float(scale) > 0 else 0.0
    hard = float(softness) < torch.finfo(dt).tiny  # 0, or so small that it is 0 in dt (worst / 0 gave NaN)
    kmax = int(count[above].max()) if bool(above.any()) else 0
    # The rays still marching: those whose result is final (past their last sample, past the far
    # side of the square, below the horizon, or -- hard shadows -- already under the surface) leave
    # the working set now and then (exact: the per-ray values do not depend on the set). Only for
    # fetches that can be subset, without autograd.
    compact = hasattr(height_fetch, "subset") and not (torch.is_grad_enabled() and any(
        getattr(x, "requires_grad", False) for x in (uv, height_at_point, light_t, scale, height_fetch)))
    idx = None  # rows of the working set (None: all)
    full = None  # (the full-size worst and under, once the working set has shrunk)
    # per ray: uv, uv step, H0, height step, sample count, 1 / count, light above (0 / 1), then the
    # weighted penetration P so far and whether a sample was under the surface (0 / 1)
    w = [uv, step_uv, h0, step_h, nf, nf.reciprocal(), above.to(dt), torch.zeros_like(h0), torch.zeros_like(h0)]
    fetch = height_fetch
    at_offset = getattr(height_fetch, "at_offset", None)
    consts = _compile.graph_scalars((scale, tol, inv_scale), dt, dev)  # (every sample's)
    for k in range(1, kmax + 1):
        k_t = torch.full((), float(k), dtype=dt, device=dev)  # (a 0-d tensor: compiled code would specialise on k)
        w_uv, w_step_uv = w[0], w[1]
        surf = at_offset(w_uv, k_t, w_step_uv) if at_offset is not None else fetch(w_uv + k_t * w_step_uv)
        w[7], w[8] = _shadow_sample(surf, *w, k_t, *consts)
        if not compact or k % COMPACT_EVERY or k == kmax:
            continue
        done = _finished(*w[:2], w[4], w[6], w[8], k_t, hard)
        left = (done == 0).nonzero()[:, 0]
        if left.numel() > (1 - COMPACT_FRACTION) * done.numel():
            continue
        full = write_back(idx, full, (w[7], w[8]))
        if left.numel() == 0:
            w = None
            break
        idx = left if idx is None else idx.index_select(0, left)
        w = [take_rows(x, left) for x in w]
        if per_ray:  # (each ray's scale, tolerance and 1 / scale, subset with the working set)
            consts = tuple(take_rows(x, left) for x in consts)
        fetch = height_fetch.subset(idx)
        at_offset = getattr(fetch, "at_offset", None)
    if w is not None:
        full = write_back(idx, full, (w[7], w[8]))
    worst, under = full if full is not None else (torch.zeros_like(h0), torch.zeros_like(h0))
    under = under > 0
    if hard:
        vis = (~under).to(dt)
    else:
        vis = (1 - worst / float(softness)).clamp(0, 1)
    return torch.where(above, vis, torch.zeros_like(vis))


@maybe_compiled
def _shadow_sample(surf, uv, step_uv, h0, step_h, nf, inv_nf, above, worst, under, k, scale, tol,
                   inv_scale):
    """Sample ``k`` (a 0-d float) of the shadow march: the penetration of the rays (``surf (N, 1)``
    the height map at ``uv + k step_uv``) and the new ``worst`` and ``under``. ``scale, tol,
    inv_scale`` are floats, or compiled 0-d tensors (:func:`~texrelief._compile.graph_scalars`). Flags are 0 / 1 floats
    (compiled, no bool is stored: Inductor's CPU bool stores are ~10x slower than eager's)."""
    uv_k = uv + k * step_uv
    # the surface is the unit square: past its border nothing casts a shadow (no wrap round)
    live = (above > 0) & (k <= nf) & inside_unit_square(uv_k)
    pen = scale * surf[:, 0] - (h0 + k * step_h)
    hit = live & (pen > tol)
    weighted = pen * inv_scale * (1 - inv_nf * k)
    return torch.where(hit, torch.maximum(worst, weighted), worst), torch.maximum(under, hit.to(under.dtype))


@maybe_compiled
def _finished(uv, step_uv, nf, above, under, k, hard: bool):
    """1 (a float) for the rays whose result can no longer change after sample ``k``: past
    their last sample, below the horizon, past the far side of the square (``uv + k step``
    moves monotonically, in floating point too: once past, it stays past), or (``hard``)
    already under the surface."""
    uv_k = uv + k * step_uv
    s, x = step_uv, uv_k
    gone = ((s[:, 0] > 0) & (x[:, 0] > 1)) | ((s[:, 0] < 0) & (x[:, 0] < 0)) | \
        ((s[:, 1] > 0) & (x[:, 1] > 1)) | ((s[:, 1] < 0) & (x[:, 1] < 0))
    done = (k >= nf) | (above == 0) | gone
    if hard:
        done = done | (under > 0)
    return done.to(nf.dtype)
