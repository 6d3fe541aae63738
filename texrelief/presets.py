"""Built-in procedural materials: ``stones`` and ``bricks``.

Each preset is generated at load time in torch, from a fixed-seed
``torch.Generator`` on the CPU, so it is the same on every machine and run, and
needs no files. Every feature is defined in continuous texture coordinates, so
a preset looks the same at any ``size`` (only sharper), and every map tiles
(wraps at the borders, as SCENE.md's repeat sampling expects). The normal and
ambient-occlusion maps are derived from the height map with
:func:`texrelief.maps.normal_from_height` and :func:`texrelief.maps.ao_from_height`
(``height_scale`` 0.2, the SCENE.md default) on the requested device and dtype.

Generation works in image coordinates ``x = (j + 0.5) / S`` (columns, = u) and
``y = (i + 0.5) / S`` (rows, down, = 1 - v).
"""
from __future__ import annotations

import math
import os

import numpy as np
import torch

from ._checks import TexreliefError, check_int
from .maps import ao_from_height, normal_from_height
from .materials import Material

__all__ = ["PRESETS", "preset", "save_preset"]

PRESETS = ("stones", "bricks")
DEFAULT_SIZE = 512
MIN_SIZE = 8
#: Height scale the derived normal and AO maps are made for (SCENE.md default).
PRESET_HEIGHT_SCALE = 0.2


def preset(name: str, size: int | None = None, device=None, dtype=torch.float32) -> Material:
    """A built-in procedural material.

    Args:
        name: one of :data:`PRESETS` (``"stones"``: rounded cobblestones of varied
            size and colour with dark gaps; ``"bricks"``: a running-bond brick
            wall, 4 bricks across and 8 rows, with recessed mortar).
        size: side of the square maps in texels (>= 8); default 512.
        device: where the maps go (default CPU).
        dtype: floating dtype of the maps.

    Returns:
        A :class:`~texrelief.materials.Material` with ``albedo (1, 3, S, S)``,
        ``height (1, 1, S, S)``, ``normal (1, 3, S, S)`` and ``ao (1, 1, S, S)``,
        all in [0, 1], ``given`` = all four maps.

    Raises:
        TexreliefError: unknown name (the message lists the valid ones) or bad size.

    Example:
        >>> preset("bricks", size=32).albedo.shape
        torch.Size([1, 3, 32, 32])
    """
    if not isinstance(name, str) or name not in PRESETS:
        raise TexreliefError(f"preset(): unknown preset {name!r} (expected one of {', '.join(PRESETS)})")
    s = DEFAULT_SIZE if size is None else check_int(size, "preset(): size", lo=MIN_SIZE)
    if not (isinstance(dtype, torch.dtype) and dtype.is_floating_point):
        raise TexreliefError(f"preset(): dtype: expected a floating torch dtype, got {dtype!r}")
    albedo, height = _GENERATORS[name](s)
    albedo = albedo.clamp(0, 1).to(device=device, dtype=dtype)[None]
    height = height.clamp(0, 1).to(device=device, dtype=dtype)[None, None]
    albedo, height = albedo.contiguous(), height.contiguous()
    normal = normal_from_height(height, PRESET_HEIGHT_SCALE)
    ao = ao_from_height(height, PRESET_HEIGHT_SCALE)
    return Material(albedo=albedo, height=height, normal=normal, ao=ao, name=name,
                    given=("albedo", "height", "normal", "ao"))


def save_preset(name: str, folder, size: int | None = None) -> dict:
    """Write a preset's maps as PNG files (for use elsewhere, e.g. an OpenGL renderer).

    Writes ``albedo.png`` (8-bit RGB), ``height.png`` (16-bit gray), ``normal.png``
    (8-bit RGB, OpenGL convention) and ``ao.png`` (8-bit gray) into ``folder``
    (made if missing), rounding as SCENE.md says: ``byte = floor(255 x + 0.5)``
    (``floor(65535 x + 0.5)`` for 16 bits).

    Args:
        name: one of :data:`PRESETS`.
        folder: output folder.
        size: side of the maps (default 512).

    Returns:
        ``{map name: path}`` of the files written.

    Example:
        >>> import tempfile
        >>> sorted(save_preset("stones", tempfile.mkdtemp(), size=16))
        ['albedo', 'ao', 'height', 'normal']
    """
    import imageio.v3 as iio

    m = preset(name, size=size)
    folder = os.fspath(folder)
    os.makedirs(folder, exist_ok=True)
    out = {}
    for n in ("albedo", "height", "normal", "ao"):
        x = getattr(m, n)[0].permute(1, 2, 0).clamp(0, 1).double().numpy()
        if n == "height":
            img = np.floor(x[:, :, 0] * 65535 + 0.5).astype(np.uint16)
        else:
            img = np.floor(x * 255 + 0.5).astype(np.uint8)
            if img.shape[2] == 1:
                img = img[:, :, 0]
        path = os.path.join(folder, f"{n}.png")
        iio.imwrite(path, img)
        out[n] = path
    return out


# ----------------------------------------------------------------------------- helpers

def _coords(s: int) -> torch.Tensor:
    """Texel centres ``(j + 0.5) / s``, float64 (s,)."""
    return (torch.arange(s, dtype=torch.float64) + 0.5) / s


def _value_noise(s: int, cells: int, gen: torch.Generator, blur: bool = False) -> torch.Tensor:
    """Tileable value noise ``(s, s)`` in about [0, 1]: a ``cells`` x ``cells`` lattice
    of uniform values, smoothly (quintic) interpolated, wrapping at the borders.
    ``blur`` first smooths the lattice (binomial 1-4-6-4-1, wrapped) and rescales
    it, which makes thresholded blobs round instead of axis-aligned."""
    lat = torch.rand(cells, cells, generator=gen, dtype=torch.float64)
    if blur:
        taps = torch.tensor([1.0, 4.0, 6.0, 4.0, 1.0], dtype=torch.float64) / 16
        for dim in (0, 1):
            lat = sum(w * torch.roll(lat, o, dims=dim) for w, o in zip(taps, range(-2, 3)))
        lat = (lat - lat.mean()) / lat.std().clamp_min(1e-12) * 0.29 + 0.5
    t = _coords(s) * cells - 0.5
    i0 = torch.floor(t)
    f = t - i0
    f = f * f * f * (f * (f * 6 - 15) + 10)
    i0 = i0.long() % cells
    i1 = (i0 + 1) % cells
    top = torch.lerp(lat[i0[:, None], i0[None, :]], lat[i0[:, None], i1[None, :]], f[None, :])
    bot = torch.lerp(lat[i1[:, None], i0[None, :]], lat[i1[:, None], i1[None, :]], f[None, :])
    return torch.lerp(top, bot, f[:, None])


def _fbm(s: int, cells: int, octaves: int, gen: torch.Generator, gain: float = 0.5) -> torch.Tensor:
    """Fractal sum of :func:`_value_noise` octaves, ``(s, s)`` centred on 0 (about [-0.5, 0.5])."""
    out = torch.zeros(s, s, dtype=torch.float64)
    amp, total = 1.0, 0.0
    for o in range(octaves):
        out += amp * (_value_noise(s, cells * 2 ** o, gen) - 0.5)
        total += amp
        amp *= gain
    return out / total


def _smoothstep(e0: float, e1: float, x: torch.Tensor) -> torch.Tensor:
    t = ((x - e0) / (e1 - e0)).clamp(0, 1)
    return t * t * (3 - 2 * t)


def _rgb(c) -> torch.Tensor:
    return torch.tensor(c, dtype=torch.float64).view(3, 1, 1)


# ----------------------------------------------------------------------------- stones

def _power_cells(s: int, sites: torch.Tensor, weight: torch.Tensor, soft: float):
    """Wrapped power diagram (weighted Voronoi) of an ``n`` x ``n`` jittered grid.

    Site ``(a, b)`` lies in grid cell ``(a, b)`` at ``sites[a, b] = (y, x)`` (jitter
    under 0.45 cell) with weight ``weight[a, b]`` (power distance ``|p - c|^2 - w``,
    ``sqrt(w)`` under half a cell); the diagram repeats with period 1.

    Returns:
        ``(cell, edge)``: ``(s, s)`` long index ``a * n + b`` of the texel's cell, and
        ``(s, s)`` float64 distance (uv units) to the cell's border, a soft minimum
        (width ``soft``) over the bisecting lines with the other sites, which rounds
        the cell's corners.
    """
    n = sites.shape[0]
    # Candidates: the 4 x 4 grid cells nearest to the texel (two on each side of it,
    # chosen per half cell), wrapped. With the bounds above on jitter and weights,
    # a site further away is never the nearest and never within a few ``soft`` of
    # the nearest border. The big (16, s, s) arrays are float32 for speed.
    x = _coords(s)
    nc = 4
    first = torch.floor(x * n - 0.5).long() - 1         # (s,) first candidate cell
    cells = first[None, :] + torch.arange(nc)[:, None]  # (4, s) unwrapped
    ci = cells % n                                      # (4, s) wrapped cell index
    shift = torch.div(cells, n, rounding_mode="floor").double()  # whole periods
    cy = ci[:, None, :, None]                           # (4, 1, s, 1) rows
    cx = ci[None, :, None, :]                           # (1, 4, 1, s) columns
    f32, k = torch.float32, nc * nc
    sy, sx, sw = sites[..., 0].to(f32), sites[..., 1].to(f32), weight.to(f32)
    dy = (sy[cy, cx] + (shift[:, None, :, None] - x[None, None, :, None]).to(f32)).reshape(k, s, s)
    dx = (sx[cy, cx] + (shift[None, :, None, :] - x[None, None, None, :]).to(f32)).reshape(k, s, s)
    power = (dy * dy + dx * dx).sub_(sw[cy, cx].reshape(k, s, s))
    best = power.argmin(0, keepdim=True)                # nearest site in the power metric
    i = torch.arange(s)
    cell = ci[best[0] // nc, i[:, None]] * n + ci[best[0] % nc, i[None, :]]
    # Distance to the bisecting line of the nearest site 1 and site j:
    # (p_j - p_1) / (2 |c_j - c_1|).
    ey = dy - dy.gather(0, best)
    ex = dx - dx.gather(0, best)
    sep = torch.sqrt(ey * ey + ex * ex)
    edge_j = ((power - power.gather(0, best)) / (2 * sep)).masked_fill_(sep < 1e-9, math.inf)
    hard = edge_j.min(0, keepdim=True).values
    edge = hard[0] - soft * torch.log(torch.exp((hard - edge_j) / soft).sum(0))
    return cell, edge.double()


_STONES_SEED = 1234
_STONES_CELLS = 9


def _stone_sites(gen: torch.Generator):
    """The stones' sites ``(n, n, 2)`` (y, x) and weights ``(n, n)``, the first draws
    of ``gen``: a jittered ``n`` x ``n`` grid (jitter 0.85 cell), weights up to
    ``(0.45 / n)^2`` (see :func:`_power_cells`)."""
    n = _STONES_CELLS
    jitter = torch.rand(n, n, 2, generator=gen, dtype=torch.float64) - 0.5
    sites = (torch.stack(torch.meshgrid(torch.arange(n), torch.arange(n), indexing="ij"), -1)
             + 0.5 + 0.85 * jitter) / n
    weight = (torch.rand(n, n, generator=gen, dtype=torch.float64) * 0.45 / n) ** 2
    return sites, weight


def _stones(s: int):
    """Cobblestones: each cell of a wrapped power diagram of a jittered 9 x 9 grid is
    a stone, a dome over the distance to the cell's border, with dark gaps."""
    gen = torch.Generator().manual_seed(_STONES_SEED)
    sites, weight = _stone_sites(gen)
    n = sites.shape[0]
    f64 = torch.float64
    gap = (0.35 + 0.65 * torch.rand(n * n, generator=gen, dtype=f64)) * 0.006
    top = 0.82 + 0.18 * torch.rand(n * n, generator=gen, dtype=f64)
    flat = 0.6 + 1.6 * torch.rand(n * n, generator=gen, dtype=f64)
    pal = torch.tensor([[0.55, 0.54, 0.52], [0.62, 0.56, 0.48], [0.50, 0.44, 0.38],
                        [0.70, 0.66, 0.58], [0.42, 0.41, 0.41], [0.60, 0.50, 0.42],
                        [0.74, 0.71, 0.66], [0.47, 0.39, 0.33]], dtype=f64)
    pick = torch.randint(0, len(pal), (n * n,), generator=gen)
    mix = torch.randint(0, len(pal), (n * n,), generator=gen)
    w = torch.rand(n * n, 1, generator=gen, dtype=f64) * 0.5
    bright = 0.8 + 0.4 * torch.rand(n * n, 1, generator=gen, dtype=f64)
    colour = ((1 - w) * pal[pick] + w * pal[mix]) * bright   # (n*n, 3)
    grain = _fbm(s, 24, 4, gen)
    blotch = _fbm(s, 6, 3, gen)
    speck = _value_noise(s, 320, gen, blur=True)
    bump = _fbm(s, 16, 3, gen)
    sand = _fbm(s, 48, 3, gen)

    stone, edge = _power_cells(s, sites, weight, soft=0.006)
    edge = edge + 0.002 * bump                          # slightly irregular outlines
    # Normalise by each stone's largest inner distance so small and large stones
    # both make a full dome.
    inner = torch.zeros(n * n, dtype=f64).scatter_reduce(
        0, stone.reshape(-1), edge.reshape(-1), reduce="amax", include_self=True)
    g = gap[stone]
    on = edge > g
    t = ((edge - g) / (inner[stone] - g).clamp_min(1e-6)).clamp(0, 1)
    # Dome: steep near the rim, rounded on top; "flat" varies the profile.
    dome = torch.sqrt(1 - (1 - t) ** (1.5 + flat[stone])) * (0.8 + 0.2 * t)
    floor = 0.04 + 0.05 * sand
    height = floor + on * (top[stone] * 0.9 * dome + 0.03 * bump * t)

    base = colour[stone].permute(2, 0, 1)               # (3, s, s)
    shade = (0.86 + 0.3 * grain + 0.22 * blotch) * (0.72 + 0.28 * dome)
    # dark and light grains
    fleck = ((speck - 0.93) * 8).clamp(0, 1) * 0.3 - ((0.1 - speck) * 8).clamp(0, 1) * 0.12
    stone_rgb = base * (shade - fleck)
    gap_rgb = _rgb((0.16, 0.14, 0.12)) * (0.8 + 0.9 * sand)
    rim = _smoothstep(0.0, 0.15, t) * on
    albedo = torch.lerp(gap_rgb, stone_rgb, rim)
    return albedo.float(), height.float()


# ----------------------------------------------------------------------------- bricks

_BRICK_COLS, _BRICK_ROWS = 4, 8
_BRICK_MORTAR = 0.0055                                 # half a mortar joint, uv units


def _bricks(s: int):
    """Running-bond brick wall, 4 bricks across x 8 rows, half-brick offset on odd rows
    (row 0 at the top starts with a joint at x = 0), recessed mortar, bevelled bricks."""
    gen = torch.Generator().manual_seed(4321)
    cols, rows, mortar = _BRICK_COLS, _BRICK_ROWS, _BRICK_MORTAR
    bevel = 0.010                                      # rounded edge width, uv units
    nb = rows * cols
    top = 0.84 + 0.1 * torch.rand(nb, generator=gen, dtype=torch.float64)
    tilt = (torch.rand(nb, 2, generator=gen, dtype=torch.float64) - 0.5) * 0.06
    tone = 0.78 + 0.34 * torch.rand(nb, 1, generator=gen, dtype=torch.float64)
    hue = torch.rand(nb, 1, generator=gen, dtype=torch.float64)
    burnt = (torch.rand(nb, 1, generator=gen, dtype=torch.float64) < 0.15).double()
    red = torch.tensor([0.62, 0.25, 0.17], dtype=torch.float64)
    orange = torch.tensor([0.68, 0.36, 0.22], dtype=torch.float64)
    dark = torch.tensor([0.36, 0.16, 0.12], dtype=torch.float64)
    colour = torch.lerp(red, orange, hue) * tone
    colour = torch.lerp(colour, dark, burnt * 0.7)     # (nb, 3)
    face = _fbm(s, 32, 4, gen)
    blotch = _fbm(s, 8, 3, gen)
    speck = _value_noise(s, 256, gen, blur=True)
    chips = _fbm(s, 48, 2, gen)
    grit = _fbm(s, 96, 2, gen)
    wobble = _fbm(s, 24, 2, gen)

    x = _coords(s)
    yr = x[:, None] * rows                              # (s, 1) rows down
    r = torch.floor(yr)
    fy = yr - r
    xs = x[None, :] * cols + 0.5 * (r % 2)              # (s, s) offset on odd rows
    c = torch.floor(xs)
    fx = xs - c
    b = r.long() * cols + c.long() % cols              # (s, s) brick id
    ex = torch.minimum(fx, 1 - fx) / cols               # distance to the brick's sides (uv)
    ey = torch.minimum(fy, 1 - fy) / rows
    soft = 0.0025                                      # soft minimum: rounded corners
    lo = torch.minimum(ex, ey)
    edge = lo - soft * torch.log(torch.exp((lo - ex) / soft) + torch.exp((lo - ey) / soft))
    edge = edge + 0.003 * wobble + 0.015 * (chips - 0.12).clamp_min(0)   # uneven, chipped edges
    t = ((edge - mortar) / bevel).clamp(0, 1)
    prof = torch.sqrt(1 - (1 - t) ** 2)                # quarter-round bevel
    face_h = top[b] + tilt[b, 0] * (fx - 0.5) + tilt[b, 1] * (fy - 0.5) + 0.05 * face - 0.04 * blotch
    mortar_h = 0.14 + 0.04 * grit
    height = torch.lerp(mortar_h, face_h, prof).clamp(0, 1)

    base = colour[b].permute(2, 0, 1)                  # (3, s, s)
    shade = 0.9 + 0.35 * face + 0.3 * blotch
    fleck = ((speck - 0.93) * 8).clamp(0, 1) * 0.3 - ((0.1 - speck) * 8).clamp(0, 1) * 0.1
    brick_rgb = base * (shade - fleck) * (0.85 + 0.15 * prof)
    mortar_rgb = _rgb((0.70, 0.68, 0.64)) * (0.92 + 0.5 * grit)
    albedo = torch.lerp(mortar_rgb, brick_rgb, _smoothstep(0.0, 0.35, t))
    return albedo.float(), height.float()


_GENERATORS = {"stones": _stones, "bricks": _bricks}
