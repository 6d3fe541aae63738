"""The heightfield grid of SCENE.md: lattice, displacement, vertex normals.

The surface is x in [-1, 1], z in [-1, 1] cut into ``n x n`` quads. Lattice
vertex (i, j) (i along z, j along x) sits at x = -1 + 2 j / n,
z = -1 + 2 i / n, uv = (j / n, 1 - i / n). Quad (i, j) is split along its
diagonal from (x1, z0) to (x0, z1): triangle ``2 q`` is (v00, v01, v10) and
triangle ``2 q + 1`` is (v01, v11, v10), q = i n + j. The grid is never stored
as a mesh: positions are derived from the lattice of heights on demand, so a
10000 x 10000 grid costs one float per vertex.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from .sampling import PaddedMap, sample


@dataclass(frozen=True)
class Heightfield:
    """A displaced (or flat) grid.

    Attributes:
        n: quads per side.
        y: ``(M, n + 1, n + 1)`` world height of each lattice vertex
           (``height_scale * h(u, v)``, or zeros for flat geometry).
    """

    n: int
    y: torch.Tensor

    @property
    def num_triangles(self) -> int:
        return 2 * self.n * self.n

    @property
    def flat(self) -> bool:
        return bool((self.y == 0).all())

    def xz(self, idx: torch.Tensor) -> torch.Tensor:
        """World x (from column j) or z (from row i) of lattice indices."""
        return idx.to(self.y.dtype) * (2.0 / self.n) - 1.0


def lattice_uv(n: int, rows: slice | None = None, device=None, dtype=torch.float32) -> torch.Tensor:
    """uv ``(R, n + 1, 2)`` of lattice rows ``rows`` (all by default)."""
    i = torch.arange(n + 1, device=device, dtype=dtype)
    if rows is not None:
        i = i[rows]
    j = torch.arange(n + 1, device=device, dtype=dtype)
    u = (j / n).expand(i.numel(), -1)
    v = (1.0 - i / n)[:, None].expand(-1, n + 1)
    return torch.stack([u, v], -1)


def make_heightfield(n: int, height: PaddedMap | None, height_scale: float,
                     device=None, dtype=torch.float32, rows_per_block: int = 1024) -> Heightfield:
    """Displace the lattice by ``height_scale * h`` sampled bilinearly with repeat.

    ``height`` None (or a scale of 0) gives flat geometry. The lattice is built in
    blocks of rows so that a huge grid never holds more than one block of uv.
    """
    m = 1 if height is None else height.data.shape[0]
    y = torch.zeros(m, n + 1, n + 1, device=device, dtype=dtype)
    if height is None or height_scale == 0:
        return Heightfield(n, y)
    for r0 in range(0, n + 1, rows_per_block):
        rows = slice(r0, min(n + 1, r0 + rows_per_block))
        uv = lattice_uv(n, rows, device, dtype)[None].expand(m, -1, -1, -1)
        y[:, rows] = sample(height, uv)[..., 0] * height_scale
    return Heightfield(n, y)


def vertex_normals(hf: Heightfield) -> torch.Tensor:
    """Per-vertex normals ``(M, n + 1, n + 1, 3)`` of the displaced grid.

    Each is the normalised sum of the (unnormalised, so area-weighted) upward
    normals of the triangles around the vertex.
    """
    y = hf.y
    d = 2.0 / hf.n
    y00, y01, y10, y11 = y[:, :-1, :-1], y[:, :-1, 1:], y[:, 1:, :-1], y[:, 1:, 1:]
    dd = torch.full_like(y00, d * d)
    # triangle (v00, v01, v10): (v10 - v00) x (v01 - v00); triangle (v01, v11, v10) likewise
    f0 = torch.stack([-(y01 - y00) * d, dd, -(y10 - y00) * d], -1)
    f1 = torch.stack([-(y11 - y10) * d, dd, -(y11 - y01) * d], -1)
    vn = torch.zeros(*y.shape, 3, device=y.device, dtype=y.dtype)
    vn[:, :-1, :-1] += f0
    vn[:, :-1, 1:] += f0 + f1
    vn[:, 1:, :-1] += f0 + f1
    vn[:, 1:, 1:] += f1
    return torch.nn.functional.normalize(vn, dim=-1)


def triangle_corners(n: int, tid: torch.Tensor):
    """Lattice indices ``(i, j)``, each ``(..., 3)``, of the corners of triangles ``tid``."""
    q = tid // 2
    half = tid - 2 * q
    i = q // n
    j = q - i * n
    one = torch.ones_like(i)
    zero = torch.zeros_like(i)
    h1 = half == 1
    # half 0: (i, j), (i, j+1), (i+1, j); half 1: (i, j+1), (i+1, j+1), (i+1, j)
    di = torch.stack([torch.where(h1, zero, zero), torch.where(h1, one, zero), one], -1)
    dj = torch.stack([torch.where(h1, one, zero), one, zero], -1)
    return i[..., None] + di, j[..., None] + dj


def lattice_clip(hf: Heightfield, mats: torch.Tensor, r0: int, r1: int) -> torch.Tensor:
    """Clip-space (x, y, w) ``(B, r1 - r0 + 1, n + 1, 3)`` of lattice rows ``r0..r1`` for each view.

    Args:
        hf: the grid, ``hf.y`` with M = 1 or B.
        mats: ``(B, 4, 4)`` world-to-clip matrices.
    """
    return lattice_clip_planar(*lattice_block(hf, mats, r0, r1)).permute(0, 2, 3, 1)


def lattice_block(hf: Heightfield, mats: torch.Tensor, r0: int, r1: int):
    """The inputs of :func:`lattice_clip_planar` for lattice rows ``r0..r1``: world x of the
    columns ``(n+1,)``, z of the rows ``(R+1,)``, heights ``(M, R+1, n+1)`` and the x, y, w rows
    of the matrices ``(B, 3, 4)``."""
    n = hf.n
    dev = hf.y.device
    x = hf.xz(torch.arange(n + 1, device=dev))
    z = hf.xz(torch.arange(r0, r1 + 1, device=dev))
    return x, z, hf.y[:, r0:r1 + 1], mats[:, [0, 1, 3], :].to(hf.y.dtype)


def lattice_clip_planar(x, z, y, rows) -> torch.Tensor:
    """Clip-space (x, y, w) ``(B, 3, R+1, n+1)`` of a lattice block (see :func:`lattice_block`):
    ``clip = row . (x, y, z, 1)``, separable in x and z."""
    cx = rows[:, :, 0, None, None] * x[None, None, None, :]
    cz = rows[:, :, 2, None, None] * z[None, None, :, None] + rows[:, :, 3, None, None]
    return cx + cz + rows[:, :, 1, None, None] * y[:, None]
