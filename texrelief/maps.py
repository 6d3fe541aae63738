"""Maps derived from a height map: tangent-space normals and ambient occlusion.

Both ops take a batched height map ``(M, 1, H, W)`` in [0, 1] laid out as in
SCENE.md ("Images and maps"): row 0 at the top, column ``j`` at
``u = (j + 0.5) / W``, row ``i`` at ``v = 1 - (i + 0.5) / H``. The map covers the
2 x 2 world square, so one texel is ``2 / W`` world units wide and ``2 / H``
tall, and the surface stands ``height_scale * h`` world units above the base
(SCENE.md, "Displacement"). Textures repeat, so both ops wrap round the
borders. Device and dtype follow the input.
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from kornia.filters import spatial_gradient

from ._checks import TexreliefError, check_finite_number, check_int

__all__ = ["normal_from_height", "ao_from_height"]

#: Side of the world square covered by a map (SCENE.md: x, z in [-1, 1]).
WORLD_SIZE = 2.0


def _check_height(height, where: str) -> torch.Tensor:
    if not isinstance(height, torch.Tensor):
        raise TexreliefError(f"{where}: expected a tensor (M, 1, H, W), got {type(height).__name__}")
    if height.dim() != 4 or height.shape[1] != 1 or height.shape[2] < 1 or height.shape[3] < 1:
        raise TexreliefError(f"{where}: expected a height map (M, 1, H, W), got {tuple(height.shape)}")
    if not height.is_floating_point():
        raise TexreliefError(f"{where}: expected a floating-point height map, got {height.dtype}")
    return height


def _working(height: torch.Tensor) -> torch.Tensor:
    """The height map in the precision the derived maps are computed in: float16 and bfloat16
    in float32 (their result cast back): half-precision Sobel sums and horizon slopes lose
    digits, and some torch releases (2.5 among them) have no CPU replication pad, kornia's filter
    border, for them."""
    return height.float() if height.dtype in (torch.float16, torch.bfloat16) else height


def _wrap_pad(x: torch.Tensor, py: int, px: int) -> torch.Tensor:
    """Pad ``(M, C, H, W)`` by ``py`` rows and ``px`` columns on each side with wrap
    (repeat), for any pad size, even one larger than the map."""
    h, w = x.shape[-2:]
    if py <= h and px <= w:
        return F.pad(x, (px, px, py, py), mode="circular")
    rows = torch.arange(-py, h + py, device=x.device) % h
    cols = torch.arange(-px, w + px, device=x.device) % w
    return x.index_select(-2, rows).index_select(-1, cols)


def normal_from_height(height: torch.Tensor, height_scale: float = 0.2,
                       flip_green: bool = False) -> torch.Tensor:
    """Tangent-space normal map of a height map, encoded as in a file.

    The surface is ``y = height_scale * h(u, v)`` over the 2 x 2 world square,
    with the tangent frame of SCENE.md (T = +x = increasing u, B = -z =
    increasing v = image up). Its normal in that frame is
    ``normalize(-dH/dt, -dH/db, 1)`` with ``dH/dt = height_scale * dh/du / 2``
    and ``dH/db = height_scale * dh/dv / 2``. The derivatives per texel are taken
    with kornia's normalised Sobel filter (:func:`kornia.filters.spatial_gradient`)
    on the map padded with wrap (textures repeat), then ``dh/du = W * dh/dcol``
    and ``dh/dv = -H * dh/drow`` (rows run down, v runs up).

    Args:
        height: ``(M, 1, H, W)`` float height map in [0, 1], 1 is highest.
        height_scale: world height of ``h = 1`` (SCENE.md ``height_scale``).
        flip_green: return the DirectX convention (green = image down) instead of
            OpenGL's (green = image up).

    Returns:
        ``(M, 3, H, W)`` normal map encoded in [0, 1], ``rgb = (n + 1) / 2``, on the
        device and in the dtype of ``height``. A flat map gives exactly
        ``(0.5, 0.5, 1)``.

    Example:
        >>> normal_from_height(torch.rand(2, 1, 16, 8)).shape
        torch.Size([2, 3, 16, 8])
    """
    given = _check_height(height, "normal_from_height()")
    height = _working(given)
    s = check_finite_number(height_scale, "normal_from_height(): height_scale")
    h, w = height.shape[-2:]
    # the Sobel filter (a convolution) in float64: torch runs float32 convolutions in TF32 on CUDA
    # by default (cudnn.allow_tf32), 10 bits of mantissa, and in bfloat16 on CPUs where asked to;
    # the derived map is then the same on every device and setting (512 x 512: 48 ms against 46)
    grad = spatial_gradient(_wrap_pad(height.double(), 1, 1), mode="sobel", order=1, normalized=True)
    grad = grad[:, 0, :, 1:-1, 1:-1]                  # (M, 2, H, W): d/dcol, d/drow per texel
    dh_du = grad[:, 0:1] * w
    dh_dv = grad[:, 1:2] * (-h)
    k = s / WORLD_SIZE
    green = k * dh_dv if flip_green else -k * dh_dv
    n = torch.cat([-k * dh_du, green, torch.ones_like(dh_du)], dim=1)
    n = F.normalize(n, dim=1, eps=1e-12)
    return ((n + 1) * 0.5).to(given.dtype)


def ao_from_height(height: torch.Tensor, height_scale: float = 0.2, directions: int = 8,
                   radius: float = 0.08, steps: int = 16) -> torch.Tensor:
    """Horizon-based ambient occlusion of a height map.

    For each texel and each of ``directions`` azimuths (evenly spaced, starting
    along +T), the height field is sampled (bilinearly, with wrap) at ``steps``
    points evenly spaced out to ``radius`` world units, the largest elevation
    angle ``a`` of the horizon seen from the texel is kept (``a >= 0``), and
    ``ao = 1 - mean over directions of sin(a)``. A flat map gives exactly 1, a
    texel at the bottom of a pit less than 1, a peak 1.

    Heights are in world units (``height_scale * h``) and distances too (a texel is
    ``2 / W`` by ``2 / H`` world units), so the result does not depend on the
    map's resolution beyond sampling.

    Args:
        height: ``(M, 1, H, W)`` float height map in [0, 1].
        height_scale: world height of ``h = 1``.
        directions: number of azimuths (>= 1).
        radius: how far the horizon is searched, in world units (> 0).
        steps: samples per azimuth (>= 1).

    Returns:
        ``(M, 1, H, W)`` ambient occlusion in [0, 1] (1 fully open), on the device
        and in the dtype of ``height``.

    Example:
        >>> ao_from_height(torch.rand(1, 1, 32, 32)).shape
        torch.Size([1, 1, 32, 32])
    """
    given = _check_height(height, "ao_from_height()")
    height = _working(given)
    s = check_finite_number(height_scale, "ao_from_height(): height_scale")
    nd = check_int(directions, "ao_from_height(): directions", lo=1)
    ns = check_int(steps, "ao_from_height(): steps", lo=1)
    r_max = check_finite_number(radius, "ao_from_height(): radius")
    if r_max <= 0:
        raise TexreliefError(f"ao_from_height(): radius: expected a value > 0, got {radius!r}")
    hh, ww = height.shape[-2:]
    px_per_world_x, px_per_world_y = ww / WORLD_SIZE, hh / WORLD_SIZE
    pad_x = int(math.ceil(r_max * px_per_world_x)) + 1
    pad_y = int(math.ceil(r_max * px_per_world_y)) + 1
    world = height * s
    padded = _wrap_pad(world, pad_y, pad_x)
    occlusion = torch.zeros_like(height)
    zero = torch.zeros_like(height)
    for d in range(nd):
        a = 2 * math.pi * d / nd
        ct, st = math.cos(a), math.sin(a)
        best = zero                                    # horizon slopes clamped at 0
        for k in range(1, ns + 1):
            r = r_max * k / ns
            ox = ct * r * px_per_world_x               # columns to the right (+u)
            oy = -st * r * px_per_world_y              # rows down (B = image up)
            sample = _bilinear_shift(padded, pad_y, pad_x, hh, ww, oy, ox)
            best = torch.maximum(best, (sample - world) * (1.0 / r))   # tan of the elevation
        # sin(atan(t)) = t / sqrt(1 + t^2)
        occlusion = occlusion + best * torch.rsqrt(best * best + 1)
    return (1 - occlusion / nd).clamp(0, 1).to(given.dtype)


def _bilinear_shift(padded: torch.Tensor, py: int, px: int, h: int, w: int,
                    oy: float, ox: float) -> torch.Tensor:
    """``f(i + oy, j + ox)`` for every texel ``(i, j)``, f the bilinear interpolant of the
    wrapped map whose padded copy (``py`` rows, ``px`` columns each side) is ``padded``."""
    iy, ix = math.floor(oy), math.floor(ox)
    fy, fx = oy - iy, ox - ix
    y0, x0 = py + iy, px + ix

    def tap(dy, dx):
        return padded[..., y0 + dy:y0 + dy + h, x0 + dx:x0 + dx + w]

    # lerp (a + f (b - a)) keeps a constant map exactly constant.
    eps = 1e-9

    def row(dy):
        return torch.lerp(tap(dy, 0), tap(dy, 1), fx) if fx > eps else tap(dy, 0)

    return torch.lerp(row(0), row(1), fy) if fy > eps else row(0)
