"""Map sampling: bilinear, wrap = repeat, texel centres at (j + 0.5) / W (SCENE.md).

``torch.nn.functional.grid_sample`` has no repeat padding, so a map is padded
once by one texel of wrap on each side (:func:`prepare`) and the uv is reduced
modulo 1 before the lookup: the bilinear footprint then never leaves the padded
map and a lookup on the border blends the first and last texel, as GL_REPEAT
does. Maps are ``(M, C, h, w)``; uv grids are channels-last ``(B, ..., 2)``.
"""
from __future__ import annotations

from typing import NamedTuple

import torch
import torch.nn.functional as F

from ._compile import maybe_compiled


class PaddedMap(NamedTuple):
    """A map ready for :func:`sample`: ``data (M, C, h + 2, w + 2)`` wrap-padded."""

    data: torch.Tensor
    h: int
    w: int

    @property
    def channels(self) -> int:
        return self.data.shape[1]


def prepare(tex: torch.Tensor) -> PaddedMap:
    """Pad ``tex (M, C, h, w)`` by one texel of wrap on every side.

    Several channels are stored channels-last: a bilinear tap then reads its channels from one
    cache line (the packed albedo + normal + AO map of the default scene: grid_sample 1.25x faster).
    """
    return prepare_packed([tex])


#: texels of more than 4 channels are stored in a multiple of 8 (32 bytes: two per cache line,
#: none straddling two); see :func:`aligned_channels`
TEXEL_ALIGN = 8


def aligned_channels(c: int) -> int:
    """Channels to store a packed texture of ``c`` channels in: ``c`` up to 4, else ``c`` rounded
    up to a multiple of :data:`TEXEL_ALIGN` (zero channels after the maps). grid_sample of the
    default scene's 7-channel albedo + normal + AO texture (512 x 512) stored in 8 took x0.84 of
    its time in 7 on the AMD machines (interleaved, one thread); 6 cost the same as 8, and 3 no
    more than 4 (so those stay)."""
    return c if c <= 4 else -(-c // TEXEL_ALIGN) * TEXEL_ALIGN


def prepare_packed(texs, channels: int | None = None) -> PaddedMap:
    """:func:`prepare` of the maps ``texs`` (each ``(M, C_k, h, w)``, same M, h, w) concatenated
    along the channels, written straight into the padded (channels-last) storage: one copy of
    each map and of the border, instead of a concatenation, a padding and a layout change (the
    default scene's 7-channel 512 x 512 texture: 1.7 ms instead of 3.2 on one thread).

    ``channels``: the channels of the storage, at least the maps' (default: theirs); the ones
    after the maps are zero (see :func:`aligned_channels`). A fetch returns them too.
    """
    m, _, h, w = texs[0].shape
    given = sum(t.shape[1] for t in texs)
    c = given if channels is None else channels
    if c < given:
        raise ValueError(f"prepare_packed(): channels={channels} is fewer than the maps' {given}")
    buf = torch.empty(m, h + 2, w + 2, c, dtype=texs[0].dtype, device=texs[0].device)
    if c > given:
        buf[..., given:] = 0
    c0 = 0
    for t in texs:
        buf[:, 1:h + 1, 1:w + 1, c0:c0 + t.shape[1]] = t.permute(0, 2, 3, 1)
        c0 += t.shape[1]
    # wrap: padded row 0 is texel row h - 1 (padded row h), row h + 1 is row 0 (padded row 1);
    # the columns likewise, after the rows, so the corners wrap both ways (h or w = 1 included)
    buf[:, 0, 1:w + 1] = buf[:, h, 1:w + 1]
    buf[:, h + 1, 1:w + 1] = buf[:, 1, 1:w + 1]
    buf[:, :, 0] = buf[:, :, w]
    buf[:, :, w + 1] = buf[:, :, 1]
    return PaddedMap(buf.permute(0, 3, 1, 2), h, w)


@maybe_compiled
def uv_to_grid(uv: torch.Tensor, h: int, w: int) -> torch.Tensor:
    """grid_sample coordinates (align_corners=False) of ``uv`` in a wrap-padded h x w map."""
    # texel coordinate in the padded map: column x = u*w - 0.5 + 1, row y = (1 - v)*h - 0.5 + 1;
    # grid_sample (align_corners=False) reads coordinate g at texel ((g + 1) * size - 1) / 2
    u = uv[..., 0]
    v = uv[..., 1]
    gx = ((u - torch.floor(u)) * w + 1) * (2.0 / (w + 2)) - 1
    gy = ((1 - (v - torch.floor(v))) * h + 1) * (2.0 / (h + 2)) - 1
    if torch.compiler.is_compiling():
        # compiled, the columns stacked: Inductor loops over the points and writes both columns
        # (a broadcast over (..., 2) instead vectorised the length-2 dimension: 4.5x slower)
        return torch.stack([gx, gy], -1)
    grid = torch.empty(u.shape + (2,), dtype=u.dtype, device=u.device)  # interleaved, as grid_sample reads it
    grid[..., 0] = gx  # (eager, column writes: ~4x faster than torch.stack(..., -1))
    grid[..., 1] = gy
    return grid


@maybe_compiled
def _offset_grid(uv: torch.Tensor, t: torch.Tensor, d: torch.Tensor, h: int, w: int) -> torch.Tensor:
    """:func:`uv_to_grid` of ``uv + t * d``."""
    return uv_to_grid.eager(uv + t * d, h, w)


def sample(pm: PaddedMap, uv: torch.Tensor) -> torch.Tensor:
    """Sample ``pm`` at ``uv (B, H, W, 2)`` -> ``(B, H, W, C)``.

    The map batch M must be 1 (shared, expanded without copy) or B.

    Example:
        >>> pm = prepare(torch.rand(1, 3, 5, 7))
        >>> sample(pm, torch.rand(2, 4, 6, 2)).shape
        torch.Size([2, 4, 6, 3])
    """
    b = uv.shape[0]
    data = pm.data
    if data.shape[0] != b:
        if data.shape[0] != 1:
            raise ValueError(f"sample(): map has {data.shape[0]} elements but uv has {b} (expected 1 or {b})")
        data = data.expand(b, -1, -1, -1)
    if data.dtype != uv.dtype:
        data = data.to(uv.dtype)
    grid = uv_to_grid(uv, pm.h, pm.w)
    out = F.grid_sample(data, grid, mode="bilinear", padding_mode="border", align_corners=False)
    return out.permute(0, 2, 3, 1)


def sample_map(tex: torch.Tensor, uv: torch.Tensor) -> torch.Tensor:
    """:func:`sample` on an unpadded map ``(M, C, h, w)``."""
    return sample(prepare(tex), uv)


class PointSampler:
    """Fetch a map at scattered points ``uv (N, 2)`` -> ``(N, C)``.

    The points are the drawn pixels of a chunk of views, sorted by view;
    ``counts`` (one per view) says how many belong to each, so that a batch of
    per-view maps (M = B) is sampled view by view. A shared map (M = 1) is
    sampled in one ``grid_sample`` call, split along the batch dimension (the
    only one grid_sample parallelises over) into one piece per thread.
    """

    def __init__(self, pm: PaddedMap, counts: list | None = None, pieces: int | None = None):
        self.pm = pm
        self.counts = counts
        if pieces is None:  # grid_sample's CPU kernel parallelises over the batch only
            pieces = 1 if pm.data.device.type != "cpu" else max(1, torch.get_num_threads())
        self.pieces = pieces

    @property
    def requires_grad(self) -> bool:
        return self.pm.data.requires_grad

    def __call__(self, uv: torch.Tensor) -> torch.Tensor:
        return self._fetch(uv, uv_to_grid(uv, self.pm.h, self.pm.w) if uv.shape[0] else None)

    def subset(self, idx: torch.Tensor) -> "PointSampler":
        """The sampler of the points ``idx`` (sorted, as the points are) of this one's."""
        counts = None
        if self.counts is not None:
            ends = torch.tensor(self.counts, device=idx.device).cumsum(0)
            view = torch.searchsorted(ends, idx, right=True)
            counts = torch.bincount(view, minlength=len(self.counts)).tolist()
        return PointSampler(self.pm, counts, self.pieces)

    def at_offset(self, uv: torch.Tensor, t: torch.Tensor, d: torch.Tensor) -> torch.Tensor:
        """``self(uv + t * d)``, the offset fused into the coordinate computation (the
        parallax march's fetch)."""
        return self._fetch(uv, _offset_grid(uv, t, d, self.pm.h, self.pm.w) if uv.shape[0] else None)

    def at_grid(self, uv: torch.Tensor, grid: torch.Tensor) -> torch.Tensor:
        """The fetch at lookup coordinates computed elsewhere (``_offset_grid(uv, t, d, pm.h, pm.w)``
        inside another compiled call: the parallax march's); ``uv`` gives the points' count."""
        return self._fetch(uv, grid if uv.shape[0] else None)

    def _fetch(self, uv: torch.Tensor, grid: torch.Tensor | None) -> torch.Tensor:
        pm = self.pm
        data = pm.data if pm.data.dtype == uv.dtype else pm.data.to(uv.dtype)
        n = uv.shape[0]
        c = data.shape[1]
        if n == 0:
            return uv.new_zeros(0, c)
        if data.shape[0] == 1:
            p = self.pieces if n >= 4096 * self.pieces else 1
            per = -(-n // p)
            if per * p != n:
                grid = torch.cat([grid, grid.new_zeros(per * p - n, 2)])
            out = F.grid_sample(data.expand(p, -1, -1, -1), grid.view(p, per, 1, 2), mode="bilinear",
                                padding_mode="border", align_corners=False)  # (p, C, per, 1)
            # (N, C) as a view of planar (C, N) storage (see texrelief.shading.stack_last)
            return out.view(p, c, per).transpose(0, 1).reshape(c, p * per)[:, :n].t()
        if self.counts is None or len(self.counts) != data.shape[0]:
            raise ValueError("PointSampler: a per-view map needs the per-view point counts")
        outs, s = [], 0
        for m, k in enumerate(self.counts):
            if k:
                g = grid[s:s + k].view(1, k, 1, 2)
                outs.append(F.grid_sample(data[m:m + 1], g, mode="bilinear", padding_mode="border",
                                          align_corners=False).view(c, k))
            s += k
        return torch.cat(outs, 1).t() if outs else uv.new_zeros(0, c)
