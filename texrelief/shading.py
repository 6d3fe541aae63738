"""Shading normal and Phong illumination (SCENE.md, "Shading normal", "Lighting").

Channels-last tensors throughout: points and normals ``(B, H, W, 3)``.
"""
from __future__ import annotations

import math

import torch

from ._compile import maybe_compiled

NORMAL_MODES = ("flat", "geometry", "map")


def stack_last(xs) -> torch.Tensor:
    """``torch.stack(xs, -1)`` as a view of planar storage ``(C, ...)``.

    torch's CPU kernels vectorise along the innermost dimension of memory only: a
    ``(N, 3)`` tensor stored point by point runs every elementwise op three values at a
    time, while the same tensor stored channel by channel (this view) runs it N at a
    time, and ops on such views keep that layout.
    """
    return torch.stack(xs, 0).movedim(0, -1)


def take_rows(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """``x[idx]`` for a 1-D long ``idx``, fast for both layouts of ``(N, C)``: a planar view
    (:func:`stack_last`) is gathered row of channels by row (``index_select`` along its first
    dimension is ~20x slower there, and boolean indexing ~6x)."""
    if x.dim() == 2 and x.stride(0) == 1 and x.shape[1] > 1:
        return x.t().index_select(1, idx).t()
    return x.index_select(0, idx)


def normalize3(x: torch.Tensor, eps: float = 1e-30) -> torch.Tensor:
    """``x / |x|`` over the last dimension of size 3, in plain elementwise ops
    (``F.normalize``'s vector norm is several times slower on CPU for 3-vectors)."""
    x0, x1, x2 = x.unbind(-1)
    return x * torch.rsqrt((x0 * x0 + x1 * x1 + x2 * x2).clamp(min=eps))[..., None]


def tbn_to_world(n_t: torch.Tensor) -> torch.Tensor:
    """``n_t.x T + n_t.y B + n_t.z N`` with the flat frame T = +x, B = -z, N = +y."""
    return stack_last([n_t[..., 0], n_t[..., 2], -n_t[..., 1]])


def shading_normal(mode: str, geometry_normal: torch.Tensor, tangent_normal: torch.Tensor | None) -> torch.Tensor:
    """The world shading normal ``(..., 3)``.

    Args:
        mode: ``flat`` (+y everywhere), ``geometry`` (interpolated vertex normals)
            or ``map`` (tangent normal through the flat TBN frame).
        geometry_normal: ``(..., 3)`` from the G-buffer.
        tangent_normal: ``(..., 3)`` decoded tangent normal (needed for ``map``).
    """
    if mode == "flat":
        zero = torch.zeros_like(geometry_normal[..., 0])
        return stack_last([zero, torch.ones_like(zero), zero])
    if mode == "geometry":
        return geometry_normal
    if mode == "map":
        return normalize3(tbn_to_world(tangent_normal))
    raise ValueError(f"normal: expected one of {', '.join(NORMAL_MODES)}, got {mode!r}")


def decode_normal(rgb: torch.Tensor, flip_green: bool = False) -> torch.Tensor:
    """Tangent normal from a sampled map: ``normalize(2 rgb - 1)`` (green negated for DirectX maps)."""
    n = rgb * 2 - 1
    if flip_green:
        n = stack_last([n[..., 0], -n[..., 1], n[..., 2]])
    return normalize3(n)


_LOG_TINY_POWER = math.log(1e-12)


def _power(x: torch.Tensor, e) -> torch.Tensor:
    """``x ** e`` for x in [0, 1], without the denormal slow path of ``pow``.

    Where the result would be below 1e-12 (x < 1e-12 ** (1 / e)) it is set to 0,
    so ``pow`` never produces denormals (5-25x slower on CPUs); the error is
    below 1e-12. ``e = 0`` gives 1 (SCENE.md: a shininess of 0 gives I_s = K_s).
    """
    if torch.compiler.is_compiling() and not isinstance(e, torch.Tensor):
        # a Python float of a compiled call: its threshold, computed in Python, became a constant of the
        # graph with no guard on e (a later call with another shininess got the first one's specular)
        e = torch.as_tensor(e, dtype=x.dtype, device=x.device)
    if isinstance(e, torch.Tensor):  # (compiled: a 0-d tensor, see texrelief.render.shade) the same, as tensors
        thresh = torch.where(e > 0, torch.exp(_LOG_TINY_POWER / torch.where(e > 0, e, torch.ones_like(e))),
                             torch.zeros_like(e))
        y = torch.pow(x.clamp(min=thresh), e)
        return torch.where(x < thresh, torch.zeros_like(y), y)
    e = float(e)
    if e == 0:
        return torch.ones_like(x)
    thresh = 1e-12 ** (1.0 / e) if e > 0 else 0.0
    y = torch.pow(x.clamp(min=thresh), e)
    return torch.where(x < thresh, torch.zeros_like(y), y)


@maybe_compiled
def phong(position, normal, albedo, eye, lights, ka, kd, ks, shininess, ao=None, model="phong", visibility=None):
    """Report equations 1-4 with the AO map on the ambient term.

    Args:
        position, normal, albedo: ``(..., 3)``; normal unit length.
        eye: camera positions broadcastable to ``(..., 3)``.
        lights: list of ``(kind, vector, color)``, each broadcastable to ``(..., 3)``; kind ``point``
            (vector = position) or ``directional`` (vector = direction the light travels).
        ka, kd, ks, shininess: Phong constants (floats or tensors broadcastable to ``(..., 1)``).
        ao: ``(..., 1)`` ambient occlusion or None (1).
        model: ``phong`` (r . v) or ``blinn`` (n . h with h = normalize(u_L + v)).
        visibility: None, or one ``(..., 1)`` shadow factor per light multiplying its I_d and I_s.

    Returns:
        ``(..., 3)`` colour clamped to [0, 1].
    """
    return _phong(position, normal, albedo, eye, lights, ka, kd, ks, shininess, ao, model, visibility)[0]


def _phong(position, normal, albedo, eye, lights, ka, kd, ks, shininess, ao, model, visibility):
    """:func:`phong`, and its per-pixel terms: the view vector, then n . u_L and the specular
    power of each light."""
    v = normalize3(eye - position)
    terms = [v]
    ia = ka if ao is None else ka * ao
    diffuse = torch.zeros_like(albedo)
    spec = torch.zeros_like(albedo)
    for li, (kind, vec, color) in enumerate(lights):
        vec = torch.as_tensor(vec, dtype=position.dtype, device=position.device)
        col = torch.as_tensor(color, dtype=position.dtype, device=position.device)
        if kind == "point":
            ul = normalize3(vec - position)
        else:
            ul = normalize3(-vec).expand_as(position)
        ndl = (normal * ul).sum(-1, keepdim=True)
        if model == "blinn":
            hv = normalize3(ul + v)
            base = (normal * hv).sum(-1, keepdim=True)
        else:
            r = 2 * ndl * normal - ul
            base = (r * v).sum(-1, keepdim=True)
        if visibility is not None:
            col = col * visibility[li]
        power = _power(base.clamp(0, 1), shininess)
        terms += [ndl, power]
        diffuse = diffuse + col * (kd * ndl.clamp(0, 1))
        spec = spec + col * (ks * power)
    return ((ia + diffuse) * albedo + spec).clamp(0, 1), terms


@maybe_compiled
def shade_pixels(normal_mode: str, geometry_normal, normal_rgb, flip_green: bool, position, albedo, eye, lights,
                 ka, kd, ks, shininess, ao=None, model="phong", visibility=None):
    """Shading normal (decoded map through the TBN frame, or geometry / flat) and Phong in one
    function, so that ``compile=True`` fuses them. Returns ``(rgb, normal)``, each ``(..., 3)``,
    then Phong's per-pixel terms: outputs too, so that compiled, Inductor computes them once
    instead of once per colour channel (the specular power three times)."""
    tn = decode_normal(normal_rgb, flip_green) if normal_rgb is not None else None
    n = shading_normal(normal_mode, geometry_normal, tn)
    rgb, terms = _phong(position, n, albedo, eye, lights, ka, kd, ks, shininess, ao, model, visibility)
    return (rgb, n) + tuple(terms)
