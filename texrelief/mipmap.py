"""Mipmaps: the mip chain of a map, OpenGL's level of detail, trilinear and anisotropic filtering.

SCENE.md samples maps bilinearly with no mipmaps "unless asked for"; this
module is the "asked for". A map ``(M, C, h, w)`` gets its mip chain once
(:func:`build_mips`): level 0 is the map, each next level is half the size of
the one before, rounded down, never below 1 texel (the sizes OpenGL gives a
non-power-of-two texture, e.g. 5 x 7 -> 2 x 3 -> 1 x 1), and every level is
wrap-padded by :func:`texrelief.sampling.prepare`, so it is sampled bilinearly
with repeat exactly like an un-mipmapped map.

The down-sampling filter is the exact area (box) filter: texel ``j`` of the
smaller level averages the texels of the larger one over the footprint
``[j n / m, (j + 1) n / m)`` (n -> m texels along an axis), each texel
weighted by how much of it lies inside. For an even size this is the 2 x 2
box; for an odd one a 3-tap filter per axis (weights ``(m - j, m, j + 1) / n``,
as in NVIDIA's non-power-of-two mipmapping). The footprints tile the map
exactly, so no wrap is needed to build a level and the mean of every level is
the mean of the map. (kornia's ``pyrdown`` / ``build_pyramid`` are a 5 x 5
Gaussian blur followed by a bilinear resize, not a box filter, so they are not
used.)

Level of detail (:func:`lod_from_derivatives`) is OpenGL's (GL 4.6 spec,
section 8.14.1): with the uv derivatives per pixel in texels of level 0,
``rho = max(|d(uv * size)/dx|, |d(uv * size)/dy|)`` and ``lambda = log2(rho)``,
clamped to ``[0, levels - 1]``. :func:`sample_trilinear` is
GL_LINEAR_MIPMAP_LINEAR (a lerp between the bilinear samples of levels
``floor(lambda)`` and ``floor(lambda) + 1``); :func:`sample_anisotropic`
averages several trilinear taps along the major axis of the pixel footprint,
each at the level of detail of the footprint divided by the tap count, as
EXT_texture_filter_anisotropic describes.

Points are scattered, ``uv (N, 2)``, like :class:`~texrelief.sampling.PointSampler`:
a shared map (M = 1) serves every point; a per-view map (M = B) needs
``counts``, the number of points of each view, the points sorted by view.
Everything is differentiable in the map, in uv, in the level of detail and in
the derivatives (the tap count of the anisotropic filter is an integer and
so piecewise constant). Device and dtype follow ``uv``.
"""
from __future__ import annotations

import math
from typing import Sequence

import torch

from ._checks import TexreliefError
from .sampling import PaddedMap, PointSampler, prepare

__all__ = ["mip_sizes", "downsample", "build_mips", "lod_from_derivatives", "sample_trilinear",
           "sample_anisotropic"]

#: footprints (in texels of level 0) below this are treated as this, so log2 and the axis ratio stay finite
_MIN_FOOTPRINT = 1e-20
#: the axis ratio is rounded up to a tap count after taking off this much, so that rounding noise on an
#: isotropic footprint (a ratio of 1 + 1 ulp) does not double the taps
_RATIO_SLACK = 1e-9


def mip_sizes(h: int, w: int) -> list:
    """Sizes ``[(h, w), (max(1, h // 2), max(1, w // 2)), ..., (1, 1)]`` of the mip chain.

    Example:
        >>> mip_sizes(5, 12)
        [(5, 12), (2, 6), (1, 3), (1, 1)]
    """
    sizes = [(int(h), int(w))]
    while sizes[-1] != (1, 1):
        a, b = sizes[-1]
        sizes.append((max(1, a // 2), max(1, b // 2)))
    return sizes


def _box_taps(n: int, device) -> tuple:
    """Indices ``(m, 3)`` and weights ``(m, 3)`` (float64) of the area filter from n to m = max(1, n // 2).

    Footprint of output texel j in units of 1 / m input texels: [j n, (j + 1) n); input
    texel i covers [i m, (i + 1) m). The overlaps are integers, so each weight is one
    rounding of an exact ratio.
    """
    m = max(1, n // 2)
    j = torch.arange(m, dtype=torch.int64, device=device)[:, None]
    taps = 2 * j + torch.arange(3, dtype=torch.int64, device=device)  # the footprint lies in [2j, 2j + 3)
    lo = torch.maximum(taps * m, j * n)
    hi = torch.minimum((taps + 1) * m, (j + 1) * n)
    wts = (hi - lo).clamp_min(0).to(torch.float64) / n
    return taps.clamp(max=n - 1), wts


def _down_axis(x: torch.Tensor, dim: int) -> torch.Tensor:
    n = x.shape[dim]
    if n == 1:
        return x
    idx, wts = _box_taps(n, x.device)
    m = idx.shape[0]
    g = x.index_select(dim, idx.reshape(-1))
    shape = list(x.shape)
    shape[dim:dim + 1] = [m, 3]
    g = g.reshape(shape)
    wshape = [1] * len(shape)
    wshape[dim], wshape[dim + 1] = m, 3
    return (g * wts.to(x.dtype).reshape(wshape)).sum(dim + 1)


def downsample(tex: torch.Tensor) -> torch.Tensor:
    """The next mip level of ``tex (M, C, h, w)``: ``(M, C, max(1, h // 2), max(1, w // 2))``.

    The exact area (box) filter of the module docstring: the 2 x 2 box for even
    sizes, a 3-tap area filter along an odd axis, nothing along an axis of 1.

    Example:
        >>> downsample(torch.rand(2, 3, 5, 8)).shape
        torch.Size([2, 3, 2, 4])
    """
    return _down_axis(_down_axis(tex, 2), 3)


def build_mips(tex: torch.Tensor) -> list:
    """The wrap-padded mip chain of ``tex (M, C, h, w)``, level 0 first.

    Args:
        tex: ``(M, C, h, w)`` float map (any size, M = 1 shared or one per view).

    Returns:
        A list of :class:`~texrelief.sampling.PaddedMap`, one per level of
        :func:`mip_sizes`, each ready for :class:`~texrelief.sampling.PointSampler`.
        Differentiable in ``tex``; device and dtype follow it.

    Example:
        >>> mips = build_mips(torch.rand(1, 3, 6, 9))
        >>> [(pm.h, pm.w) for pm in mips], mips[1].data.shape
        ([(6, 9), (3, 4), (1, 2), (1, 1)], torch.Size([1, 3, 5, 6]))
    """
    if not isinstance(tex, torch.Tensor) or tex.dim() != 4 or tex.shape[2] < 1 or tex.shape[3] < 1:
        got = tuple(tex.shape) if isinstance(tex, torch.Tensor) else type(tex).__name__
        raise TexreliefError(f"build_mips(): expected a map (M, C, h, w), got {got}")
    if not tex.is_floating_point():
        raise TexreliefError(f"build_mips(): expected a floating-point map, got {tex.dtype}")
    levels = [prepare(tex)]
    while tex.shape[2:] != (1, 1):
        tex = downsample(tex)
        levels.append(prepare(tex))
    return levels


def _num_levels(h: int, w: int) -> int:
    return int(math.floor(math.log2(max(h, w)))) + 1


def _texel_lengths(duv: torch.Tensor, h: int, w: int) -> torch.Tensor:
    """``|d(uv * (w, h))|``: length of a uv derivative in texels of level 0, ``(...)``."""
    return torch.sqrt((duv[..., 0] * w) ** 2 + (duv[..., 1] * h) ** 2)


def _clamped_log2(rho: torch.Tensor, levels: int) -> torch.Tensor:
    return torch.log2(rho.clamp_min(_MIN_FOOTPRINT)).clamp(0, levels - 1)


def lod_from_derivatives(duv_dx: torch.Tensor, duv_dy: torch.Tensor, h: int, w: int,
                         levels: int | None = None) -> torch.Tensor:
    """OpenGL's level of detail from the screen-space derivatives of uv.

    ``rho = max(|(du/dx w, dv/dx h)|, |(du/dy w, dv/dy h)|)`` (texels of level 0
    per pixel step), ``lambda = log2(rho)`` clamped to ``[0, levels - 1]``.

    Args:
        duv_dx, duv_dy: ``(..., 2)`` derivatives of uv along image x (one column
            to the right) and y (one row); any sign convention, only lengths count.
        h, w: size of level 0 of the map.
        levels: number of mip levels (default: the full chain of an h x w map,
            ``floor(log2(max(h, w))) + 1``).

    Returns:
        ``(...)`` level of detail, same dtype and device as the derivatives.

    Example:
        >>> d = torch.tensor([[4 / 64, 0.0]])
        >>> lod_from_derivatives(d, d.flip(-1), 64, 64)
        tensor([2.])
    """
    if duv_dx.shape != duv_dy.shape or duv_dx.shape[-1:] != (2,):
        raise TexreliefError(f"lod_from_derivatives(): expected duv_dx and duv_dy (..., 2) of the same shape, "
                             f"got {tuple(duv_dx.shape)} and {tuple(duv_dy.shape)}")
    levels = _num_levels(h, w) if levels is None else int(levels)
    rho = torch.maximum(_texel_lengths(duv_dx, h, w), _texel_lengths(duv_dy, h, w))
    return _clamped_log2(rho, levels)


def _views(counts: Sequence[int], device) -> torch.Tensor:
    return torch.repeat_interleave(torch.arange(len(counts), device=device),
                                   torch.as_tensor(list(counts), device=device))


def _check_points(where: str, mips, uv: torch.Tensor, counts):
    if not mips:
        raise TexreliefError(f"{where}: no mip levels given")
    if uv.dim() != 2 or uv.shape[1] != 2:
        raise TexreliefError(f"{where}: expected uv (N, 2), got {tuple(uv.shape)}")
    m = mips[0].data.shape[0]
    if m == 1:
        return None
    if counts is None or len(counts) != m:
        raise TexreliefError(f"{where}: a map with {m} elements needs counts, the points of each of its {m} views, "
                             f"got {None if counts is None else len(counts)} counts")
    if sum(counts) != uv.shape[0]:
        raise TexreliefError(f"{where}: counts add up to {sum(counts)} but uv has {uv.shape[0]} points")
    return _views(counts, uv.device)


def sample_trilinear(mips: Sequence[PaddedMap], uv: torch.Tensor, lod: torch.Tensor,
                     counts: Sequence[int] | None = None) -> torch.Tensor:
    """GL_LINEAR_MIPMAP_LINEAR: lerp of the bilinear samples of levels floor(lod) and floor(lod) + 1.

    Level k gets the weight ``max(0, 1 - |lod - k|)`` (lod clamped to
    ``[0, levels - 1]``), so an integer lod reads one level only and equals its
    bilinear sample exactly. Each level is sampled for the points that use it.

    Args:
        mips: the chain of :func:`build_mips` (maps ``(M, C, ., .)``, M = 1 or B).
        uv: ``(N, 2)`` texture coordinates (repeat wrap).
        lod: ``(N,)`` level of detail (e.g. :func:`lod_from_derivatives`).
        counts: with M = B, the points of each view (the points sorted by view).

    Returns:
        ``(N, C)`` filtered values in the dtype and on the device of ``uv``.

    Example:
        >>> mips = build_mips(torch.rand(1, 3, 16, 16))
        >>> sample_trilinear(mips, torch.rand(5, 2), torch.rand(5) * 4).shape
        torch.Size([5, 3])
    """
    view = _check_points("sample_trilinear()", mips, uv, counts)
    if lod.shape != uv.shape[:1]:
        raise TexreliefError(f"sample_trilinear(): expected lod ({uv.shape[0]},) for uv {tuple(uv.shape)}, "
                             f"got {tuple(lod.shape)}")
    n, c = uv.shape[0], mips[0].channels
    lod = lod.to(uv.dtype).clamp(0, len(mips) - 1)
    out = uv.new_zeros(n, c)
    for k, pm in enumerate(mips):
        wk = (1 - (lod - k).abs()).clamp_min(0)
        use = wk > 0
        if n == 0 or not bool(use.any()):
            continue
        if bool(use.all()):
            sub = None if view is None else list(counts)
            out = out + PointSampler(pm, sub)(uv) * wk[:, None]
            continue
        idx = use.nonzero()[:, 0]
        sub = None if view is None else torch.bincount(view[idx], minlength=len(counts)).tolist()
        out = out.index_add(0, idx, PointSampler(pm, sub)(uv[idx]) * wk[idx, None])
    return out


def sample_anisotropic(mips: Sequence[PaddedMap], uv: torch.Tensor, duv_dx: torch.Tensor, duv_dy: torch.Tensor,
                       max_taps: int = 8, counts: Sequence[int] | None = None) -> torch.Tensor:
    """Anisotropic filtering: trilinear taps along the major axis of the pixel footprint.

    With ``Px = |duv_dx|`` and ``Py = |duv_dy|`` in texels of level 0, the
    footprint's major axis is the longer derivative, ``P_max = max(Px, Py)``,
    ``P_min = min(Px, Py)``. The tap count is ``N = min(ceil(P_max / P_min),
    max_taps)`` (the ratio less 1e-9, so that rounding noise does not add a
    tap), the taps sit at ``uv + ((i + 0.5) / N - 0.5) * major`` for
    i = 0..N-1 (evenly spread over the footprint, one pixel long), each a
    trilinear sample at ``lod = log2(P_max / N)``, and the result is their
    mean (EXT_texture_filter_anisotropic). While ``N`` is not capped,
    ``P_max / N`` is about ``P_min``: the level of the minor axis; capped, the
    level is coarser so that the taps still cover the footprint without
    aliasing. An isotropic footprint (``Px == Py``) gives ``N = 1``, i.e.
    :func:`sample_trilinear` at :func:`lod_from_derivatives`.

    Args:
        mips: the chain of :func:`build_mips`.
        uv: ``(N, 2)`` texture coordinates.
        duv_dx, duv_dy: ``(N, 2)`` derivatives of uv per pixel along image x and y.
        max_taps: the most taps per point (the GL maximum anisotropy, >= 1).
        counts: with M = B, the points of each view (the points sorted by view).

    Returns:
        ``(N, C)`` filtered values in the dtype and on the device of ``uv``.

    Example:
        >>> mips = build_mips(torch.rand(1, 1, 32, 32))
        >>> dx, dy = torch.tensor([[0.25, 0.0]]).expand(6, 2), torch.tensor([[0.0, 0.03]]).expand(6, 2)
        >>> sample_anisotropic(mips, torch.rand(6, 2), dx, dy).shape
        torch.Size([6, 1])
    """
    view = _check_points("sample_anisotropic()", mips, uv, counts)
    if duv_dx.shape != uv.shape or duv_dy.shape != uv.shape:
        raise TexreliefError(f"sample_anisotropic(): expected duv_dx and duv_dy {tuple(uv.shape)} like uv, got "
                             f"{tuple(duv_dx.shape)} and {tuple(duv_dy.shape)}")
    if isinstance(max_taps, bool) or not isinstance(max_taps, int) or max_taps < 1:
        raise TexreliefError(f"sample_anisotropic(): max_taps must be an integer >= 1, got {max_taps!r}")
    n, c = uv.shape[0], mips[0].channels
    if n == 0:
        return uv.new_zeros(0, c)
    h, w = mips[0].h, mips[0].w
    duv_dx, duv_dy = duv_dx.to(uv.dtype), duv_dy.to(uv.dtype)
    px, py = _texel_lengths(duv_dx, h, w), _texel_lengths(duv_dy, h, w)
    x_major = px >= py
    major = torch.where(x_major[:, None], duv_dx, duv_dy)
    pmax = torch.maximum(px, py)
    pmin = torch.minimum(px, py)
    with torch.no_grad():  # the tap count is an integer: piecewise constant
        ratio = pmax / pmin.clamp_min(_MIN_FOOTPRINT)
        taps = torch.ceil(ratio - _RATIO_SLACK).clamp(1, max_taps).to(torch.int64)
        taps = torch.where(pmax <= _MIN_FOOTPRINT, torch.ones_like(taps), taps)
    nt = taps.to(uv.dtype)
    lod = _clamped_log2(pmax / nt, len(mips))
    if max_taps == 1 or bool((taps == 1).all()):
        return sample_trilinear(mips, uv, lod, counts)
    t = torch.arange(max_taps, device=uv.device)
    used = t[None, :] < taps[:, None]                                     # (N, T)
    pt, tt = used.nonzero(as_tuple=True)                                  # point-major: sorted by view
    frac = (tt.to(uv.dtype) + 0.5) / nt[pt] - 0.5
    tap_uv = uv[pt] + frac[:, None] * major[pt]
    sub = None if view is None else torch.bincount(view[pt], minlength=len(counts)).tolist()
    vals = sample_trilinear(mips, tap_uv, lod[pt], sub)
    return uv.new_zeros(n, c).index_add(0, pt, vals / nt[pt, None])
