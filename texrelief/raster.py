"""Rasterization in torch: triangles in clip space -> z-buffer of (depth, triangle id).

The method is 2D homogeneous rasterization (Olano & Greer 1997). For a
triangle with clip-space vertices ``v_k = (x_k, y_k, w_k)`` the edge functions
``e_k = v_{k+1} x v_{k+2}`` evaluated at a pixel centre ``p = (x_ndc, y_ndc, 1)``
give ``b_k = e_k . p``, proportional to the perspective-correct barycentrics:
``lambda_k = b_k / sum(b)``, and the eye depth of the point is
``w = det / sum(b)``. A pixel is covered when every ``b_k`` has the sign of
``det`` (so the point is in front of the eye), and drawn when its depth lies
in [near, far] -- which is what OpenGL's clipping against the near and far
planes gives, without splitting triangles. The screen bounding box is that of
the triangle clipped to the near plane, so a triangle crossing the camera plane
covers only what it must.

Pixels exactly on an edge go to one side only (a tie rule on the edge
direction, exact because a shared edge has exactly negated edge functions), so
a mesh is drawn watertight with no pixel drawn twice.

Visibility is one int64 ``scatter_reduce_(amin)`` of keys
``(float32_bits(depth) << 32) | triangle_id`` per pixel. Work is split in
chunks of triangles and of candidate pixels, so cost and memory grow with
(triangles + covered pixels), never with their product.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from . import _compile
from ._compile import maybe_compiled
from ._checks import TexreliefError
from .cameras import NEAR, Cameras, pixel_centre_ndc
from .grid import Heightfield, lattice_block, lattice_clip_planar

EMPTY = torch.iinfo(torch.int64).max
#: candidate (triangle, pixel) pairs processed at once (on a CPU: a dense call's working set in cache)
CANDIDATE_CHUNK = 1 << 18
#: the most on CUDA, where every dense call is 32 kernels whatever its size (a few microseconds
#: of launch each, more than the GPU spends on 2**18 candidates), and no more than half the
#: z-buffer's pixels (a dense call's working set, ~64 bytes a candidate, stays within the chunk's
#: share of the memory estimate, ``render._WORK_FLOATS``): a 256-view chunk of the default scene
#: tests 2**22 at once. See :data:`MIN_DENSE_CANDIDATES_CUDA` for the counts of kernels
CANDIDATE_CHUNK_CUDA = 1 << 22
#: on CUDA, the most candidates of the boxes enumerated pixel by pixel (:func:`_rasterize_large`)
#: at once, and no more than 1/8 of the z-buffer's pixels: those gather their triangle's records,
#: ~150 bytes a candidate (64 views of the default scene, with 2**22 candidates a call and rare
#: classes folded below 2**20: a peak of 3.2x the returned buffers without this bound, 1.8x with it)
LARGE_CANDIDATE_CHUNK_CUDA = 1 << 20


def _candidate_chunk(zbuf: torch.Tensor, large: bool = False) -> int:
    """Candidates one dense call of ``zbuf``'s render tests (:data:`CANDIDATE_CHUNK`, or on CUDA
    up to :data:`CANDIDATE_CHUNK_CUDA`), or with ``large`` one call of :func:`_rasterize_large`."""
    if zbuf.device.type == "cpu":
        return CANDIDATE_CHUNK
    if large:
        return min(LARGE_CANDIDATE_CHUNK_CUDA, max(CANDIDATE_CHUNK, zbuf.numel() // 8))
    return min(CANDIDATE_CHUNK_CUDA, max(CANDIDATE_CHUNK, zbuf.numel() // 2))


@dataclass(frozen=True)
class Fragments:
    """Visibility of a rasterized batch (channels-last, PyTorch3D-like).

    Attributes:
        tri_id: ``(B, H, W)`` int64 triangle index drawn at each pixel, -1 where none.
        bary: ``(B, H, W, 3)`` perspective-correct barycentrics, 0 where none.
        depth: ``(B, H, W)`` eye-space depth along the view axis, 0 where none.
        mask: ``(B, H, W)`` bool, a triangle is drawn.
    """

    tri_id: torch.Tensor
    bary: torch.Tensor
    depth: torch.Tensor
    mask: torch.Tensor


def new_zbuffer(b: int, h: int, w: int, device=None) -> torch.Tensor:
    """An empty z-buffer ``(B * H * W,)`` int64."""
    return torch.full((b * h * w,), EMPTY, dtype=torch.int64, device=device)


def _near_clipped_box(tri: torch.Tensor):
    """NDC box ``(xmin, xmax, ymin, ymax)`` of triangles that cross the near plane: the corners in
    front and the points where the edges cross the plane."""
    xs, ys, ws = tri.unbind(-1)  # (T, 3) each
    front = ws >= NEAR
    big = torch.finfo(tri.dtype).max
    ws_safe = torch.where(front, ws, torch.ones_like(ws))
    px, py = xs / ws_safe, ys / ws_safe
    lo_x = [torch.where(front, px, torch.full_like(px, big))]
    hi_x = [torch.where(front, px, torch.full_like(px, -big))]
    lo_y = [torch.where(front, py, torch.full_like(py, big))]
    hi_y = [torch.where(front, py, torch.full_like(py, -big))]
    for i, j in ((0, 1), (1, 2), (2, 0)):
        wa, wb = ws[:, i], ws[:, j]
        cross = (wa - NEAR) * (wb - NEAR) < 0
        t = torch.where(cross, (NEAR - wa) / torch.where(cross, wb - wa, torch.ones_like(wa)), torch.zeros_like(wa))
        ix = (xs[:, i] + t * (xs[:, j] - xs[:, i])) / NEAR
        iy = (ys[:, i] + t * (ys[:, j] - ys[:, i])) / NEAR
        lo_x.append(torch.where(cross, ix, torch.full_like(ix, big))[:, None])
        hi_x.append(torch.where(cross, ix, torch.full_like(ix, -big))[:, None])
        lo_y.append(torch.where(cross, iy, torch.full_like(iy, big))[:, None])
        hi_y.append(torch.where(cross, iy, torch.full_like(iy, -big))[:, None])
    return (torch.cat(lo_x, -1).amin(-1), torch.cat(hi_x, -1).amax(-1), torch.cat(lo_y, -1).amin(-1),
            torch.cat(hi_y, -1).amax(-1))


# The compiled functions hold their float constants as literals: NEAR and FAR through the helpers
# below, the box and pre-test margins and the pixel offsets where they are used. Under
# torch.compile(dynamic=True), Dynamo makes every float it reads from a global (or from a default
# argument) a tensor input of the graph, built again at each call: ~25 us per float and call on
# these CPUs, and a render of the default scene makes ~130 compiled calls that read 2-4 of them.
# A literal is a constant of the graph. tests/test_raster.py checks the helpers against NEAR and
# FAR; tests/test_compiled.py that no such input is left.

def _front(w):
    """``w >= NEAR``: in front of the near plane (or on it)."""
    return w >= _compile.constant(0.01, w.dtype)  # (eager, a cached 0-d tensor: see _compile.constant)


def _behind(w):
    """``w < NEAR`` (not ``~_front(w)``: both are False for NaN)."""
    return w < _compile.constant(0.01, w.dtype)


def _clamped_to_near(w):
    """``w.clamp(min=NEAR)``."""
    return w.clamp(min=0.01)


def _depth_in_range(depth):
    """``NEAR <= depth <= FAR``."""
    return (depth >= _compile.constant(0.01, depth.dtype)) & (depth <= _compile.constant(100.0, depth.dtype))


def _pixel_coords(xn, yn, h: int, w: int):
    """NDC to pixel units: pixel c's centre at x_ndc = 2 (c + 0.5) / W - 1 maps to c, row r's at
    y_ndc = 1 - 2 (r + 0.5) / H to r."""
    return (xn + 1) * (w / 2) - 0.5, (1 - yn) * (h / 2) - 0.5


def _centre_span(f, n: int):
    """The first and last pixel centre at or after / at or before pixel coordinate ``f`` (a margin
    of 1e-3 pixel keeps centres on the line; the edge functions decide exactly), clamped to [-1, n]."""
    return torch.ceil((f - 1e-3).clamp(-1, n)), torch.floor((f + 1e-3).clamp(-1, n))


def _pixel_box(xmin, xmax, ymin, ymax, h: int, w: int):
    """Rows/cols ``r0, nr, c0, nc`` of the pixel centres in an NDC box (``nr, nc <= 0``: none)."""
    fx0, fy1 = _pixel_coords(xmin, ymax, h, w)
    fx1, fy0 = _pixel_coords(xmax, ymin, h, w)
    c0 = _centre_span(fx0, w)[0].long().clamp(0, w - 1)
    c1 = _centre_span(fx1, w)[1].long().clamp(max=w - 1)
    r0 = _centre_span(fy1, h)[0].long().clamp(0, h - 1)
    r1 = _centre_span(fy0, h)[1].long().clamp(max=h - 1)
    return r0, r1 - r0 + 1, c0, c1 - c0 + 1


#: rows of a vertex record (see :func:`_vertex_records`)
_VX, _VY, _VW, _CLO, _CHI, _RLO, _RHI, _FX, _FY = range(9)
_VREC = 9
#: rows of the vertex-major copy of a lattice block's records (the set-up's 7, padded to 32 bytes)
_VERTEX_MAJOR_ROWS = 8
#: rows of a vertex record that the per-triangle set-up reads
_SETUP_ROWS = 7


#: eager, vertex records of at least this many vertices are written row by row (see
#: :func:`_vertex_records`); smaller ones are stacked (one op instead of ~20: ~60 us a block)
ROW_BY_ROW_RECORDS_FROM = 1 << 16


@maybe_compiled
def _vertex_records(x, y, ww, h: int, w: int):
    """``(9, ...)`` record per vertex: clip-space x, y, w, the pixel-centre span it reaches and its
    pixel coordinates.

    Rows ``_CLO, _CHI`` are the first column whose centre is at or right of the vertex and
    the last at or left of it (``ceil`` / ``floor`` of its pixel x, with a small margin, clamped
    to [-1, W]); ``_RLO, _RHI`` the same for rows. A triangle's box of centres is then the min of
    its corners' ``_CLO`` to the max of their ``_CHI``, exactly :func:`_pixel_box` of its
    projected corners. Vertices behind the near plane get an empty span (the box of a triangle
    crossing the plane is computed from its clipped polygon instead). ``_FX, _FY`` are the
    vertex's position in pixel units (pixel c's centre at ``_FX = c``; meaningless behind the
    near plane).

    Records are planar (one row per quantity, vertices along the last dimension): torch's CPU
    kernels vectorise along the innermost dimension only, so every per-triangle and
    per-candidate tensor here keeps the triangles innermost.
    """
    back = _behind(ww).to(x.dtype)  # 1 behind the near plane (arithmetic, not torch.where: ~10x cheaper)
    ws = _clamped_to_near(ww)  # = w in front
    fx, fy = _pixel_coords(x / ws, y / ws, h, w)
    del ws
    rows = {_VX: x, _VY: y, _VW: ww, _FX: fx, _FY: fy}
    del fx, fy
    # compiled (one fused pass) or small, the rows are stacked at the end; eager and large, each is
    # written into the record once computed and its temporaries freed, not all nine rows and their
    # stack at once (4.8 MB each for a 10000x10000 grid's lattice block of 13 rows of quads): that
    # rasterizer's peak held 28.1 MiB over the process's start, not 30.7
    rec = None
    if not torch.compiler.is_compiling() and x.numel() >= ROW_BY_ROW_RECORDS_FROM:
        rec = torch.empty((_VREC,) + x.shape, dtype=x.dtype, device=x.device)
        for i, v in rows.items():
            rec[i].copy_(v)
        rows = {i: rec[i] for i in rows}
    for lo, hi, f, n in ((_CLO, _CHI, _FX, w), (_RLO, _RHI, _FY, h)):
        first, last = _centre_span(rows[f], n)
        pushed = back * (n + 2)  # behind: pushed past the image, so that min/max over a triangle's corners ignore them
        if rec is None:
            rows[lo], rows[hi] = first + pushed, last - pushed
        else:
            torch.add(first, pushed, out=rec[lo])
            torch.sub(last, pushed, out=rec[hi])
        del first, last, pushed
    return rec if rec is not None else torch.stack([rows[i] for i in range(_VREC)])


@maybe_compiled
def _lattice_records(x, z, y, rows, h: int, w: int, vertex_major: bool = False):
    """:func:`_vertex_records` of a lattice block (:func:`~texrelief.grid.lattice_block`),
    projected in the same call (compiled, one pass), and with ``vertex_major`` also its first 8
    rows vertex by vertex, ``(B, R+1, n+1, 8)`` (else None): the compiled set-up gathers its
    triangles' corners from that copy (see :func:`_setup_sorted`)."""
    clip = lattice_clip_planar(x, z, y, rows)  # (B, 3, R+1, n+1)
    vrec = _vertex_records.eager(clip[:, 0], clip[:, 1], clip[:, 2], h, w)
    return vrec, (vrec[:_VERTEX_MAJOR_ROWS].movedim(0, -1).contiguous() if vertex_major else None)


#: boxes up to 16 x 16 pixels are tested as dense blocks, grouped by these widths and heights
_LEVELS = (1, 2, 3, 4, 6, 8, 12, 16)
_LARGE = len(_LEVELS) ** 2  # class of the boxes enumerated pixel by pixel
_CROSS = _LARGE + 1  # (grid path) class of the triangles crossing the near plane: boxed after set-up
_DROPPED = _LARGE + 2  # class of the triangles that cover no pixel centre
#: level of a box extent 0..17 (17: beyond the largest level)
_LEVEL_OF = [0] + [sum(e > lv for lv in _LEVELS) for e in range(1, 18)]
#: candidates per triangle of each dense class
_CLASS_AREA = [_LEVELS[c // len(_LEVELS)] * _LEVELS[c % len(_LEVELS)] for c in range(_LARGE)]
#: a dense class with fewer candidates than this in a block is drawn with another class (see
#: :func:`_merge_rare`): a dense call costs ~130-300 us of per-op overhead eager, ~60 us compiled.
#: Against 2**12, on the AMD machine (`compare_commits.py`, one thread): one view of the default
#: scene per call x0.906 eager / x0.944 compiled, 16 views x1.01 / x0.99, the 1000x1000 grid x0.99;
#: 2**14 was 5-6% slower again on one view
MIN_DENSE_CANDIDATES = 1 << 13
#: candidates that rare classes may add to blocks more than 4x their own (see :func:`_merge_rare`),
#: where that leaves no box to draw pixel by pixel (whose call costs ~0.35 ms of fixed overhead
#: eager, the time of ~18,000 dense candidates)
ROOMY_FOLD_CANDIDATES = 2 * MIN_DENSE_CANDIDATES
#: the most on CUDA (see :func:`_fold_thresholds`), where a dense call's 32 kernels cost
#: ~0.2 ms of launches, the time the GPU takes for tens of millions of candidates: rarer, a class is
#: drawn with a roomier one. A 256-view call of the default scene (2**24 pixels, one chunk): 28
#: dense calls at 1.23x the candidates, not 332 (with the sizes of 2026-12-23: chunks of 2**22
#: pixels, blocks of 2**20 triangles, 2**18 candidates a call, this threshold 2**13). Kernels of
#: that call, counted on tests/fake_cuda.py's emulated GPU: 1,806, not 14,026 (ATen operations,
#: views included: 3,368, not 29,201); of the 1000x1000 grid, 4 views at 512x512: 2,385 operations,
#: not 4,085. Not yet timed on a GPU (``benchmarks/chunk_sizes.py --device cuda``, a step of
#: ``benchmarks/gpu_check.sh``, times these sizes against those before)
MIN_DENSE_CANDIDATES_CUDA = 1 << 19


def _fold_thresholds(device, pixels: int) -> tuple:
    """:func:`_merge_rare`'s ``(rare below, roomy budget)`` on ``device``: :data:`MIN_DENSE_CANDIDATES`
    and :data:`ROOMY_FOLD_CANDIDATES` on a CPU; elsewhere a z-buffer of ``pixels`` (views x H x W)
    takes up to :data:`MIN_DENSE_CANDIDATES_CUDA`, 1/32 of its pixels (a small call folds no more
    candidates than it has room for: 16 views of the default scene peaked at 4x their returned
    buffers with the whole threshold), and a budget of twice that."""
    if torch.device(device).type == "cpu":
        return MIN_DENSE_CANDIDATES, ROOMY_FOLD_CANDIDATES
    least = min(MIN_DENSE_CANDIDATES_CUDA, max(MIN_DENSE_CANDIDATES, pixels // 32))
    return least, 2 * least

# rows of the per-triangle record: edge functions e0, e1, e2 and their sum S, each
# a * x + (b * y + c) in NDC (sign-normalised: covered <=> every e_k > thr_k and S > 0), then
# |det| (depth = |det| / S)
_A, _B, _C, _THR, _ADET = slice(0, 4), slice(4, 8), slice(8, 12), slice(12, 16), 16
#: the rows of the edges' thresholds alone. The candidate tests skip the sum's, ``S > thr_3``:
#: the depth test (``NEAR <= |det| / S <= FAR``, :func:`_keys`) decides the same. A triangle that
#: reaches the tests is ok or has ``|det|`` 0 or not finite (triangles wholly behind the near
#: plane are dropped with their class): ok, ``thr_3 = 0`` and ``|det| > 0``, so a depth >= NEAR > 0
#: means S > 0 (S = +-0 gives an infinite depth); not ok, ``thr_3 = +inf`` and the depth is 0, an
#: infinity or NaN, which no depth test passes. One comparison and one ``&`` fewer per candidate
_EDGE_THR = slice(_THR.start, _THR.stop - 1)
_TREC = 17
# rows of the integer record: recorded id, first pixel of the box in the z-buffer, box rows/cols
_TID, _PIX, _R0, _C0, _NR, _NC = range(6)


def _cross(a, b):
    """``a x b`` of 3-tuples of tensors from separate multiplies and subtractions, so that
    ``a x b == -(b x a)`` exactly (a fused multiply-add would break the antisymmetry that makes
    shared edges watertight)."""
    a0, a1, a2 = a
    b0, b1, b2 = b
    return a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0


def edge_functions(tri: torch.Tensor):
    """Edge-function coefficients ``(..., 3, 3)`` and determinant ``(...)`` of ``tri (..., 3, 3)``.

    Row k is ``v_{k+1} x v_{k+2}``; ``b_k(p) = row_k . (px, py, 1)``.
    """
    v0, v1, v2 = (tuple(v.unbind(-1)) for v in tri.unbind(-2))
    e = [_cross(v1, v2), _cross(v2, v0), _cross(v0, v1)]
    det = v0[0] * e[0][0] + v0[1] * e[0][1] + v0[2] * e[0][2]
    return torch.stack([torch.stack(r, -1) for r in e], -2), det


@maybe_compiled
def _setup(r0: torch.Tensor, r1: torch.Tensor, r2: torch.Tensor, view: torch.Tensor, tid: torch.Tensor,
           h: int, w: int):
    """Per-triangle set-up from the corners' vertex records ``r0, r1, r2 (7, T)``.

    Returns the float record ``(17, T)`` (sign-normalised edge functions, their sum, tie
    thresholds -- +inf on the sum for a triangle that is not ok, i.e. degenerate or wholly
    behind the near plane, so it covers nothing --, |det|) and the integer record ``(6, T)``
    (the box of a triangle crossing the near plane is still to be computed). Compiled, it
    outputs no bool tensor: Inductor's CPU stores of bools are ~10x slower than eager's.

    A centre exactly on an edge goes to the side whose edge normal (a, b) is "left/top":
    ``e_k > thr_k`` with ``thr_k = 0``, or ``-tiny`` (i.e. ``e_k >= 0``) on those edges. A
    shared edge has exactly negated coefficients, so exactly one of its two triangles takes
    the pixel. The coefficients are computed in float64 and then rounded: float32 edge lines
    computed directly miss the shared vertex by a few ulps, and on fine grids a pixel centre
    now and then falls in the sliver between them (a hole); rounding keeps them antisymmetric.
    """
    dt = r0.dtype
    hp = torch.float64
    v = [(r[_VX].to(hp), r[_VY].to(hp), r[_VW].to(hp)) for r in (r0, r1, r2)]
    e = [_cross(v[1], v[2]), _cross(v[2], v[0]), _cross(v[0], v[1])]
    det = v[0][0] * e[0][0] + v[0][1] * e[0][1] + v[0][2] * e[0][2]
    del v  # (eager: each float64 temporary is freed once used, see below)
    tiny = -torch.finfo(dt).tiny
    front_any = _front(r0[_VW]) | _front(r1[_VW]) | _front(r2[_VW])
    ok = (det != 0) & torch.isfinite(det) & front_any
    if torch.compiler.is_compiling():
        # one stack, not row-by-row writes (which torch.compile turns into a select over every row)
        sgn = 1 - 2 * (det < 0).to(hp)
        rows = []
        for j in range(3):  # coefficient a, b, c of e0, e1, e2 and of S = e0 + e1 + e2 (in front where > 0)
            rows += [(e[k][j] * sgn).to(dt) for k in range(3)] + [((e[0][j] + e[1][j] + e[2][j]) * sgn).to(dt)]
        for a, b in zip(rows[0:3], rows[4:7]):  # the tie rule: e_k >= 0 on left/top edges
            rows.append(((a > 0) | ((a == 0) & (b > 0))).to(dt) * tiny)
        rec = torch.stack(rows + [1 / ok.to(dt) - 1, det.abs().to(dt)])
    else:
        # eager, each row goes straight into the record (rounded by the copy), so that the rows and
        # their stack are not in memory together (with the float64 corners and edges freed once
        # used, the eager set-up's peak is ~0.6x what it was); the sign is applied to the rounded
        # rows in one pass (exact: rounding to nearest commutes with negation), and the tie rule
        # runs on the three edges at once: 20 fewer passes over the triangles
        rec = torch.empty((_TREC,) + det.shape, dtype=dt, device=det.device)
        for j in range(3):
            for k in range(3):
                rec[4 * j + k].copy_(e[k][j])
            rec[4 * j + 3].copy_(e[0][j] + e[1][j] + e[2][j])
        rec[:12].mul_(1 - 2 * (det < 0).to(dt))
        del e
        a, b = rec[0:3], rec[4:7]
        torch.mul(((a > 0) | ((a == 0) & (b > 0))).to(dt), tiny, out=rec[12:15])
        torch.sub(1 / ok.to(dt), 1, out=rec[15])  # S > 0, or S > inf (never) for a triangle that is not ok
        rec[16].copy_(det.abs())
        return rec, _box_record(r0, r1, r2, view, tid, h, w)
    c0, c1, rr0, rr1 = (x.to(tid.dtype) for x in _corner_span(r0, r1, r2))  # (int64, or int32 ids: int32)
    c0, c1, rr0, rr1 = c0.clamp(0, w - 1), c1.clamp(max=w - 1), rr0.clamp(0, h - 1), rr1.clamp(max=h - 1)
    nr, nc = rr1 - rr0 + 1, c1 - c0 + 1
    irec = torch.stack([tid, view * (h * w) + rr0 * w + c0, rr0, c0, nr, nc])
    return rec, irec


def _box_record(r0, r1, r2, view, tid, h: int, w: int):
    """Eager, the integer record of :func:`_setup` (the compiled set-up stacks the same rows),
    written row by row: the spans of columns and rows taken together (rows ``_CLO, _RLO`` and
    ``_CHI, _RHI`` are every other row), ~10 fewer passes over the triangles and no stack."""
    irec = torch.empty((6,) + tid.shape, dtype=tid.dtype, device=tid.device)
    lo = torch.minimum(torch.minimum(r0[_CLO:_RHI:2], r1[_CLO:_RHI:2]), r2[_CLO:_RHI:2])  # first column, row
    hi = torch.maximum(torch.maximum(r0[_CHI:_RHI + 1:2], r1[_CHI:_RHI + 1:2]), r2[_CHI:_RHI + 1:2]).to(tid.dtype)
    irec[_TID].copy_(tid)
    c0, rr0, nc, nr = irec[_C0], irec[_R0], irec[_NC], irec[_NR]
    c0.copy_(lo[0]).clamp_(0, w - 1)  # (a float copied into an integer tensor: truncated, as .to does)
    rr0.copy_(lo[1]).clamp_(0, h - 1)
    torch.sub(hi[0].clamp_(max=w - 1), c0, out=nc).add_(1)
    torch.sub(hi[1].clamp_(max=h - 1), rr0, out=nr).add_(1)
    torch.mul(view, h * w, out=irec[_PIX]).add_(rr0, alpha=w).add_(c0)
    return irec


def _corner_span(a, b, c):
    """The first and last column and row of pixel centres that the corners' vertex records
    ``a, b, c`` reach (``min _CLO, max _CHI, min _RLO, max _RHI``; not clamped to the image)."""
    return (torch.minimum(torch.minimum(a[_CLO], b[_CLO]), c[_CLO]),
            torch.maximum(torch.maximum(a[_CHI], b[_CHI]), c[_CHI]),
            torch.minimum(torch.minimum(a[_RLO], b[_RLO]), c[_RLO]),
            torch.maximum(torch.maximum(a[_RHI], b[_RHI]), c[_RHI]))


def _classify(nr, nc, ok):
    """Size class of boxes ``nr x nc`` (``_DROPPED`` where empty or not ``ok``)."""
    lut = torch.tensor(_LEVEL_OF, device=nr.device)
    lw, lh = lut.index_select(0, nc.clamp(0, 17)), lut.index_select(0, nr.clamp(0, 17))
    top = len(_LEVELS)
    cls = lw * top + lh
    cls = cls + ((lw == top) | (lh == top)).long() * (_LARGE - cls)  # selects by arithmetic (exact on ints)
    return cls + (~(ok & (nr > 0) & (nc > 0))).long() * (_DROPPED - cls)


def rasterize_clip(tri: torch.Tensor, h: int, w: int, zbuf: torch.Tensor, id_offset: int = 0,
                   candidate_chunk: int | None = None) -> None:
    """Rasterize triangles into ``zbuf`` in place.

    Args:
        tri: ``(B, T, 3, 3)`` clip-space (x, y, w) of T triangles for each of B views.
        h, w: image size.
        zbuf: ``(B * H * W,)`` int64 from :func:`new_zbuffer`.
        id_offset: triangle ``t`` of this call is recorded as ``id_offset + t``.
        candidate_chunk: (triangle, pixel) pairs tested at once (default: see :func:`_candidate_chunk`).
    """
    b, t = tri.shape[:2]
    k = torch.arange(b * t, device=tri.device)
    view = k // t
    rasterize_triangles(tri.reshape(b * t, 3, 3), view, k - view * t + id_offset, h, w, zbuf, candidate_chunk)


def rasterize_triangles(tri: torch.Tensor, view: torch.Tensor, tid: torch.Tensor, h: int, w: int,
                        zbuf: torch.Tensor, candidate_chunk: int | None = None) -> None:
    """Rasterize ``tri (K, 3, 3)`` clip-space (x, y, w) triangles of views ``view (K,)`` into ``zbuf``.

    ``tid (K,)`` is the id recorded for each.
    """
    if tri.shape[0] == 0:
        return
    p = tri.permute(2, 1, 0).contiguous()  # (x/y/w, corner, K)
    rec = _vertex_records(p[0], p[1], p[2], h, w)  # (7, 3, K)
    _rasterize_records(rec[:, 0], rec[:, 1], rec[:, 2], view, tid, h, w, zbuf, candidate_chunk)


def _rasterize_records(r0, r1, r2, view, tid, h: int, w: int, zbuf: torch.Tensor,
                       candidate_chunk: int | None = None) -> None:
    """Rasterize the triangles with corner vertex records ``r0, r1, r2 (7, K)``.

    Small triangles (the common case) are tested as dense blocks of candidate pixels, grouped
    by box size, with their per-triangle data broadcast rather than gathered; larger ones
    enumerate exactly the pixels of their box. Both evaluate the same expression for a pixel,
    so the result does not depend on the path.
    """
    rec, irec = _setup(r0, r1, r2, view, tid, h, w)
    fr = [r[_VW] >= NEAR for r in (r0, r1, r2)]
    crossing = (fr[0] | fr[1] | fr[2]) & ~(fr[0] & fr[1] & fr[2])
    ok = rec[_THR.stop - 1] == 0  # (+inf where not ok)
    cls = _classify(irec[_NR], irec[_NC], ok)
    cross = crossing.nonzero()[:, 0]
    if cross.numel():  # rare: the box of the part in front of the near plane
        tri = torch.stack([r[_VX:_VW + 1, cross].t() for r in (r0, r1, r2)], 1)  # (C, 3, 3)
        cr0, cnr, cc0, cnc = _pixel_box(*_near_clipped_box(tri), h, w)
        irec[:, cross] = torch.stack([irec[_TID, cross], view[cross] * (h * w) + cr0 * w + cc0, cr0, cc0, cnr,
                                      cnc]).to(irec.dtype)  # (int32 where the ids are, see rasterize_grid)
        cls[cross] = _classify(cnr, cnc, ok[cross])
    cls = cls.to(torch.uint8)  # sorting bytes is ~6x faster than int64
    counts = torch.bincount(cls, minlength=_DROPPED + 1).tolist()
    kept = sum(counts[:_DROPPED])
    if kept == 0:
        return
    # classes contiguous, dropped ones cut
    order, counts = _merge_rare(_class_order(cls)[:kept], counts, zbuf.numel())
    rec, irec = rec.index_select(1, order), irec.index_select(1, order)  # (3x faster than rec[:, order])
    _draw_classes(rec, irec, counts, 0, h, w, zbuf, candidate_chunk)


#: torch's CPU sort is a radix sort from this many integer keys on (``at::internal::GRAIN_SIZE``),
#: a comparison sort below (~45 ns a key here): a class list of :data:`CLASS_SORT_PADDED_FROM` keys
#: or more and fewer than this is padded up to it before sorting (one view of the default scene:
#: 20,000 triangles, 0.95 against 0.14 ms on one thread, 0.83 against 0.10 on two)
RADIX_SORT_MIN = 1 << 15
#: shorter lists are sorted as they are (4,000 keys: 0.13 ms either way)
CLASS_SORT_PADDED_FROM = 1 << 12


def _class_order(cls: torch.Tensor) -> torch.Tensor:
    """``torch.argsort(cls, stable=True)`` of a flat uint8 class list, padded past the CPU's
    comparison-sort sizes (see :data:`RADIX_SORT_MIN`) with keys that sort last (255, above every
    class), which the result leaves out: the same order."""
    n = cls.numel()
    if cls.device.type == "cpu" and CLASS_SORT_PADDED_FROM <= n < RADIX_SORT_MIN:
        return torch.argsort(torch.cat([cls, cls.new_full((RADIX_SORT_MIN - n,), 255)]), stable=True)[:n]
    return torch.argsort(cls, stable=True)


def _merge_rare(order: torch.Tensor, counts: list, pixels: int):
    """Fold the dense classes with fewer than :data:`MIN_DENSE_CANDIDATES` candidates (on CUDA
    up to :data:`MIN_DENSE_CANDIDATES_CUDA` for a z-buffer of ``pixels``, see
    :func:`_fold_thresholds`) into others: their per-call overhead would outweigh their tests.

    ``order`` lists triangles sorted by class (class sizes ``counts``). A class's blocks can test
    any box they contain (a block past a triangle's box tests nothing there). A rare class goes
    to the smallest populated class whose blocks contain its boxes, if that at most quadruples
    its candidates; the rare classes left share the block containing all their boxes, under the
    same bound, or else go to ``_LARGE`` (enumerated pixel by pixel). Returns the new order and
    counts: the triangles grouped by the class they are drawn with, groups in class order, and
    within a group by their own class (the crossings ``_CROSS`` last, as they were).
    """
    least, roomy_budget = _fold_thresholds(order.device, pixels)
    dense = [c for c in range(_LARGE) if counts[c]]
    rare = [c for c in dense if counts[c] * _CLASS_AREA[c] < least]
    if not rare:
        return order, counts
    hosts = set(dense).difference(rare)
    target = {c: c for c in hosts}
    left = []
    # with no box to draw pixel by pixel, a rare class may also take a roomier block than 4x, while
    # the candidates so added stay within a budget: that spares the pixel-by-pixel call (~90 ops)
    budget = roomy_budget if not counts[_LARGE] else 0

    def roomy(c, t):  # whether c may go to t past the 4x bound (and then spend the budget)
        nonlocal budget
        cost = counts[c] * _CLASS_AREA[t]
        if cost > budget:
            return False
        budget -= cost
        return True
    for c in rare:  # (the smallest host, the first in class order among equal areas)
        t = next((t for t in _HOSTS_BY_AREA[c] if t in hosts), None)
        if t is None:
            t = next((t for t in _CONTAINERS_BY_AREA[c] if t in hosts and roomy(c, t)), None)
        if t is None:
            left.append(c)
        else:
            target[c] = t
    if left:
        top = len(_LEVELS)
        shared = max(c // top for c in left) * top + max(c % top for c in left)
        for c in left:
            target[c] = shared if _holds(shared, c) or roomy(c, shared) else _LARGE
    target[_LARGE] = _LARGE
    folded = [[] for _ in range(_LARGE + 1)]  # each target's classes, in class order
    for c in sorted(target):
        folded[target[c]].append(c)
    starts = [0]
    for cnt in counts:
        starts.append(starts[-1] + cnt)
    # the new order as runs of the old one: consecutive classes that stay consecutive are one slice
    # (Python-side, this was ~230 us a block, one view of the default scene, with a dict scan per
    # class and a slice per class)
    runs, new = [], [0] * len(counts)
    for t, c in [(t, c) for t, cs in enumerate(folded) for c in cs] + [(_CROSS, _CROSS)]:  # (crossings last)
        if counts[c]:
            new[t] += counts[c]
            if runs and runs[-1][1] == starts[c]:
                runs[-1][1] = starts[c + 1]
            else:
                runs.append([starts[c], starts[c + 1]])
    pieces = [order[a:b] for a, b in runs]
    return (pieces[0] if len(pieces) == 1 else torch.cat(pieces)), new


def _contains(t: int, c: int) -> bool:
    """Whether dense class ``t``'s blocks contain class ``c``'s boxes (as wide and as tall)."""
    top = len(_LEVELS)
    return t // top >= c // top and t % top >= c % top


def _holds(t: int, c: int) -> bool:
    """Whether dense class ``t``'s blocks contain class ``c``'s boxes, at most 4x its candidates."""
    return _contains(t, c) and _CLASS_AREA[t] <= 4 * _CLASS_AREA[c]


#: for each dense class, the classes that can take it in (:func:`_holds`), smallest first (ties in
#: class order)
_HOSTS_BY_AREA = [sorted((t for t in range(_LARGE) if _holds(t, c)), key=lambda t: (_CLASS_AREA[t], t))
                  for c in range(_LARGE)]
#: for each dense class, every class whose blocks contain its boxes, smallest first (ties in class order)
_CONTAINERS_BY_AREA = [sorted((t for t in range(_LARGE) if _contains(t, c)), key=lambda t: (_CLASS_AREA[t], t))
                       for c in range(_LARGE)]


def _draw_classes(rec, irec, counts: list, first: int, h: int, w: int, zbuf: torch.Tensor,
                  candidate_chunk: int | None = None) -> None:
    """Test and scatter set-up triangles sorted by class: ``rec, irec`` hold positions
    ``first .. first + K`` of the sorted order whose class sizes are ``counts`` (dense classes,
    then ``_LARGE``); the classes, or parts of them, in that range are drawn, ``candidate_chunk``
    candidates at a time (default: :func:`_candidate_chunk`)."""
    large_chunk = candidate_chunk or _candidate_chunk(zbuf, large=True)
    candidate_chunk = candidate_chunk or _candidate_chunk(zbuf)
    k_all = rec.shape[1]
    start = 0
    box, ids = irec[_R0:], irec[:_R0]
    if k_all and max(h, w) < 2 ** 24 and _compile.int32_on_cpu(rec.device, zbuf.numel()) \
            and (irec.dtype == torch.int32 or int(irec[_TID].max()) < 2 ** 31):
        # compiled on the CPU the dense blocks read the boxes as floats (exact: < 2^24) and the
        # ids as int32 (2x on these tests on an AVX2-only CPU; an int32 record, from
        # rasterize_grid, already fits)
        box, ids = box.to(rec.dtype), ids.to(torch.int32)
    for c, cnt in enumerate(counts[:_LARGE + 1]):
        a, b = max(start, first), min(start + cnt, first + k_all)
        start += cnt
        if a >= b:
            continue
        a, b = a - first, b - first
        if c == _LARGE:
            _rasterize_large(rec[:, a:b], irec[:, a:b], h, w, zbuf, large_chunk)
            continue
        bw, bh = _LEVELS[c // len(_LEVELS)], _LEVELS[c % len(_LEVELS)]
        per = max(1, candidate_chunk // (bw * bh))
        for k0 in range(a, b, per):
            k1 = min(k0 + per, b)
            pix, key = _dense_keys(rec[:, k0:k1], box[:, k0:k1], ids[:, k0:k1], bh, bw, h, w, zbuf.numel())[:2]
            zbuf.scatter_reduce_(0, pix.view(-1), key.view(-1), reduce="amin")


def _edge_values(a, b, c, px, py):
    """The edge functions at pixel centres, ``(b * py + c) + a * px``: the one expression every
    path evaluates (dense blocks compute ``b * py + c`` once per row and ``a * px`` once per
    column, then add them), so a pixel's value is bit-identical whichever path tests it."""
    return (b * py + c) + a * px


def _keys(depth, tid, inside):
    """z-buffer keys ``(float32_bits(depth) << 32) | tid``, ``EMPTY`` (never wins) where not
    ``inside`` or outside [near, far] (arithmetic, not ``where``: that is ~10x slower on CPUs).

    With int32 ids (compiled on the CPU, see :func:`_draw_classes`) the same keys are built from
    their 32-bit halves: Inductor's AVX2 code emulates the int64 arithmetic lane by lane."""
    inside = inside & _depth_in_range(depth)
    bits = depth.to(torch.float32).view(torch.int32)
    if tid.dtype == torch.int32:
        hi = torch.where(inside, bits, EMPTY >> 32)
        lo = torch.where(inside, tid, -1).to(torch.int64) & 0xFFFFFFFF
        return (hi.to(torch.int64) << 32) | lo
    key = (bits.to(torch.int64) << 32) | tid
    # inside - 1 is 0 where inside and -1 (every bit) where not: key | -1 == -1, and & EMPTY then
    # gives EMPTY there (and clears the sign of NaN depths' bits). (One pass and no int64 multiply
    # fewer than key | (~inside) * EMPTY: eager dense calls x0.971)
    return (key | (inside.to(torch.int64) - 1)) & EMPTY


def _block_offsets(bh: int, bw: int, w: int, box_dtype, ids_dtype, dt, dev) -> tuple:
    """A dense block's column and row offsets ``(bw, 1)``, ``(bh, 1)`` (``box_dtype``), its pixels'
    offsets in the z-buffer ``(bh, bw, 1)`` (``ids_dtype``) and a NaN (``dt``). :func:`_dense_keys`
    builds them in its graph when compiled, and eager takes them from :func:`_cached_block_offsets`."""
    dc = torch.arange(bw, device=dev, dtype=box_dtype)[:, None]
    dr = torch.arange(bh, device=dev, dtype=box_dtype)[:, None]
    off = torch.arange(bh, device=dev, dtype=ids_dtype)[:, None] * w + torch.arange(bw, device=dev, dtype=ids_dtype)
    return dc, dr, off[:, :, None], torch.full((), float("nan"), dtype=dt, device=dev)


#: the eager dense blocks' offsets (:func:`_block_offsets`) by their arguments; never written in place
_BLOCK_OFFSETS: dict = {}


def _cached_block_offsets(*key) -> tuple:
    """:func:`_block_offsets`, cached for the eager dense calls (built at every call, their ten
    small operations cost ~70 us of a ~500 us call)."""
    got = _BLOCK_OFFSETS.get(key)
    if got is None:
        if len(_BLOCK_OFFSETS) >= 4096:  # (shapes x image widths x dtypes x devices: a few dozen in use)
            _BLOCK_OFFSETS.clear()
        with torch.inference_mode(False):  # (ordinary tensors, whichever mode the first call runs in)
            got = _BLOCK_OFFSETS[key] = _block_offsets(*key)
    return got


@maybe_compiled
def _dense_keys(rec, box, ids, bh: int, bw: int, h: int, w: int, size: int):
    """Pixel indices and z-buffer keys ``(bh, bw, K)`` of the ``bh x bw`` blocks at each box's
    corner (``EMPTY`` where not covered: scattering every candidate is cheaper than compacting the
    covered ones). The caller flattens them: flattened in here, Inductor computes the indices in
    one scalar loop over the flat index, with three 64-bit divisions per candidate to recover
    (row, column, triangle) — 2x the cost of the whole block test on these CPUs.

    ``box`` holds the rows ``_R0 .. _NC`` of the integer record, ``ids`` the rows ``_TID, _PIX``:
    int64 both, or (compiled on the CPU, see :func:`_draw_classes`) float and int32, which give
    the same results. Candidates outside a triangle's box get NaN coordinates, so every
    comparison fails there. Tensors are ``(..., K)``: the triangles innermost. Also returns the
    per-triangle terms ``a * px (4, bw, K)`` and ``b * py + c (4, bh, K)`` of the edge functions
    (see the code).
    """
    dev, dt = rec.device, rec.dtype
    r0, c0, nr, nc = (box[i - _R0] for i in (_R0, _C0, _NR, _NC))
    offsets = _block_offsets if torch.compiler.is_compiling() else _cached_block_offsets
    dc, dr, off, nan = offsets(bh, bw, w, box.dtype, ids.dtype, dt, dev)
    # (integers below 2^24 are exact floats; the offsets as literals, see _front)
    px, py = pixel_centre_ndc(c0 + dc, r0 + dr, w, h, dt, 0.0, 0.0)
    px = torch.where(dc < nc, px, nan)  # (bw, K)
    py = torch.where(dr < nr, py, nan)  # (bh, K)
    ax = rec[_A, None] * px  # (4, bw, K)
    byc = rec[_B, None] * py + rec[_C, None]  # (4, bh, K)
    # a block past the box may run past the image: those candidates are EMPTY, any index will do
    pix = (ids[_PIX] + off).clamp_(max=size - 1)
    e = byc[:, :, None] + ax[:, None]  # (4, bh, bw, K): _edge_values, separably
    gt = e[:3] > rec[_EDGE_THR, None, None]  # (the sum's test is the depth's: see _EDGE_THR)
    inside = gt[0] & gt[1] & gt[2]  # (bh, bw, K)
    # ax and byc are returned too: compiled, Inductor then stores them once and its loop over the
    # candidates reads them, instead of recomputing the pixel centres for each candidate and edge
    # (1.3x on these candidate tests, 0.5 ms per view of the default scene on one thread)
    return pix.to(torch.int64), _keys(rec[_ADET] / e[3], ids[_TID], inside), ax, byc


@maybe_compiled
def _large_keys(rec, irec, k, rows, cols, h: int, w: int):
    """Pixel indices and z-buffer keys of the covered candidates ``(k, rows, cols)`` (triangle, pixel)."""
    px, py = pixel_centre_ndc(cols, rows, w, h, rec.dtype, 0.0, 0.0)  # (literals: see _front)
    r = rec.index_select(1, k)
    e = _edge_values(r[_A], r[_B], r[_C], px, py)  # (4, N)
    gt = e[:3] > r[_EDGE_THR]  # (see _EDGE_THR)
    ir = irec.index_select(1, k)
    return (ir[_PIX] - ir[_R0] * w - ir[_C0] + rows * w + cols,
            _keys(r[_ADET] / e[3], ir[_TID], gt[0] & gt[1] & gt[2]))


def _rasterize_large(rec, irec, h: int, w: int, zbuf: torch.Tensor, candidate_chunk: int) -> None:
    """Enumerate exactly the pixels of each (large) box, in ranges of ``candidate_chunk``."""
    dev = rec.device
    nc = irec[_NC]
    count = irec[_NR] * nc
    ends = torch.cumsum(count, 0)
    starts = ends - count
    total = int(ends[-1])
    for a in range(0, total, candidate_chunk):
        z = min(a + candidate_chunk, total)
        tlo, thi = torch.searchsorted(ends, torch.tensor([a, z - 1], device=dev), right=True).tolist()
        thi += 1
        part = torch.minimum(ends[tlo:thi], torch.tensor(z, device=dev)) - \
            torch.maximum(starts[tlo:thi], torch.tensor(a, device=dev))
        k = torch.repeat_interleave(torch.arange(tlo, thi, device=dev), part, output_size=z - a)
        off = torch.arange(a, z, device=dev) - starts.index_select(0, k)
        ncol = nc.index_select(0, k)
        dr = off // ncol
        pix, key = _large_keys(rec, irec, k, irec[_R0].index_select(0, k) + dr,
                               irec[_C0].index_select(0, k) + (off - dr * ncol), h, w)
        zbuf.scatter_reduce_(0, pix, key, reduce="amin")


#: triangles set up at once by :func:`rasterize_grid` on a CPU, per thread (more threads want
#: more work per op); on CUDA :data:`TRIANGLES_PER_BLOCK_CUDA`. A block's triangles are drawn class
#: by class, one call each: 2**17 (4 views of the default scene in one block) against 2**16 made
#: renders of the default scene 3% (eager) to 7% (compiled) faster; the 1000x1000 grid the same
TRIANGLES_PER_BLOCK = 1 << 17
#: the same on CUDA: a 256-view chunk of the default scene (4.9 million triangles) is one block
#: (each block draws its classes in calls of their own, see :data:`MIN_DENSE_CANDIDATES_CUDA`); a
#: grid coarse enough not to be pre-tested (:func:`fine_grid`) has under half a triangle a pixel,
#: so a block's records (~120 bytes a triangle while set up) stay within a chunk's memory estimate
TRIANGLES_PER_BLOCK_CUDA = 1 << 23


def _triangles_per_block(device) -> int:
    if torch.device(device).type != "cpu":
        return TRIANGLES_PER_BLOCK_CUDA
    threads = torch.get_num_threads()
    return TRIANGLES_PER_BLOCK * max(1, threads)


#: quad-views of the lattice projected at once on a CPU: this many per thread, and as many more
#: (so 2**17 on one thread, 3 * 2**16 on two); on CUDA ``1 << 21``. Against 2**16 per thread, the
#: 1000x1000 grid (4 views at 512x512) renders 4-7% faster on one thread and 4-6% on two,
#: eager and compiled (fewer blocks, so fewer calls: 63 blocks of 16 rows took ~540 compiled calls),
#: at a peak of 1.8x (one thread) and 1.9x (two) the returned buffers; 2**17 per thread on two
#: threads gave the same speed at 1.96x
QUADS_PER_BLOCK = 1 << 16


def _quads_per_block(device) -> int:
    if torch.device(device).type != "cpu":
        return 1 << 21
    return QUADS_PER_BLOCK * (max(1, torch.get_num_threads()) + 1)


def fine_grid(n: int, h: int, w: int) -> bool:
    """Whether :func:`rasterize_grid` pre-tests the quads of an ``n x n`` grid in ``h x w`` views
    in screen space: it pays where triangles are about a pixel or smaller (then few of them
    are set up)."""
    return 2 * n * n >= h * w // 2


def rasterize_grid(hf: Heightfield, cameras, triangles_per_block: int | None = None,
                   zbuf: torch.Tensor | None = None, quads_per_block: int | None = None) -> torch.Tensor:
    """Z-buffer ``(B * H * W,)`` int64 of the grid for every camera.

    The grid is streamed in blocks of quad rows, so memory is bounded by the
    block and the image, whatever the grid size. Each lattice vertex is
    projected once per view, with the span of pixel centres it reaches; from
    its corners' records every triangle of the block gets its size class (or is
    culled: no pixel centre in its box, or clearly outside its box's only
    centre, see :func:`_grid_classes`) before any per-triangle set-up. The
    survivors are sorted by class, gathered in that order and set up in pieces
    of ``triangles_per_block`` (default: see :data:`TRIANGLES_PER_BLOCK`), so the
    set-up records are never re-ordered. A block holds at most ``quads_per_block``
    quad-views (default: see :data:`QUADS_PER_BLOCK`).
    """
    b, h, w = len(cameras), cameras.height, cameras.width
    if zbuf is None:
        zbuf = new_zbuffer(b, h, w, hf.device)
    # no gradient reaches an integer z-buffer, so it is drawn in inference mode: each of its
    # many small ops skips autograd's and the version counters' dispatch. The z-buffer itself is made outside
    # it, an ordinary tensor drawn in place. Whole renders (compare_commits.py, one thread, AMD): the
    # default scene x0.963 (16 views) / x0.938 (1 view) eager, x0.971 / x0.978 compiled; the
    # 1000x1000 grid (4 views at 512x512) x0.937 eager
    with torch.inference_mode():
        _rasterize_grid(hf, cameras, zbuf, triangles_per_block or _triangles_per_block(hf.device), quads_per_block)
    return zbuf


def _rasterize_grid(hf: Heightfield, cameras, zbuf: torch.Tensor, triangles_per_block: int,
                    quads_per_block: int | None) -> None:
    b, h, w = len(cameras), cameras.height, cameras.width
    mats = cameras.full_matrix().to(hf.dtype)
    n = hf.n
    max_rows = max(1, (quads_per_block or _quads_per_block(hf.device)) // max(1, n * b))
    rows = max(1, min(max_rows, triangles_per_block // max(1, 2 * n * b)))
    pretest = fine_grid(n, h, w)
    lut = _class_table(hf.device)  # (an argument of the compiled calls: a cache lookup in them would be a guard)
    # compiled on the CPU the index arithmetic runs in int32, so does the set-up's integer record
    small = _compile.int32_on_cpu(hf.device, b * h * w, 2 * b * n * n, b * (n + 1) * (n + 1))
    # compiled on the CPU, where most triangles are set up (no pre-test), the set-up gathers their
    # corners from a vertex-major copy of the records (default scene 3% faster; fine grids, which
    # set up a few percent of their triangles, 12% slower with it: the copy costs more)
    vertex_major = not pretest and _compile.compiled_on_cpu(hf.device)
    r1 = 0
    while r1 < n:
        r0, r1 = r1, min(n, r1 + rows)
        vrec, vmaj = _lattice_records(*lattice_block(hf, mats, r0, r1), h, w, vertex_major)  # (9, B, R+1, n+1)
        if pretest:  # fine grids: most quads hold no centre; classify the others, compacted
            q = _quad_keep(vrec, w, h).view(-1).nonzero()[:, 0]  # (view R + i) n + j
            if small:
                q = q.to(torch.int32)
            cls = _classes_at(vrec.view(_VREC, -1), q, lut, n, r1 - r0, w, h).view(-1)  # (2, Q)
        else:
            v = vrec
            q = None
            cls = torch.stack(_grid_classes(v[:, :, :-1, :-1], v[:, :, :-1, 1:], v[:, :, 1:, :-1], v[:, :, 1:, 1:],
                                            lut, w, h, False), 1).view(-1)  # (B, 2, R, n)
        counts = torch.bincount(cls, minlength=_DROPPED + 1).tolist()
        kept = sum(counts[:_DROPPED])
        if kept:
            _draw_block(vrec, q, cls, counts, kept, r0, r1 - r0, n, h, w, zbuf, triangles_per_block, small, vmaj)
        # next block: about triangles_per_block survivors at this block's keep rate (fine grids keep few)
        rate = kept / (2.0 * b * (r1 - r0) * n)
        rows = max(1, min(max_rows, int(triangles_per_block / max(rate, 1e-3) // (2 * n * b))))


def _draw_block(vrec, q, cls, counts: list, kept: int, r0: int, nrows: int, n: int, h: int, w: int,
                zbuf: torch.Tensor, triangles_per_block: int, small: bool = False, vmaj=None) -> None:
    """Set up and draw the ``kept`` classified triangles of a lattice block, in class order.

    ``cls`` is flat over ``(B, 2, R, n)`` (``q`` None), or over ``(2, Q)`` for the quads ``q``
    kept by :func:`_quad_keep`. With ``small``, indices are int32 (see :func:`rasterize_grid`);
    with ``vmaj`` (the vertex-major copy of ``vrec``) the set-up gathers the corners from it.
    """
    # classes contiguous (stable: views in order), dropped cut
    order, counts = _merge_rare(_class_order(cls)[:kept], counts, zbuf.numel())
    src = vrec.view(_VREC, -1)
    ncross = counts[_CROSS]
    boxed = kept - ncross  # dense and large classes, then the near-plane crossings
    if small:  # (see rasterize_grid)
        order = order.to(torch.int32)
    corners_from = src if vmaj is None else vmaj.view(-1, _VERTEX_MAJOR_ROWS)
    for p0 in range(0, boxed, triangles_per_block):
        part = order[p0:min(p0 + triangles_per_block, boxed)]
        rec, irec = _setup_sorted(corners_from, part, q, n, nrows, r0, h, w, vmaj is not None)[:2]
        _draw_classes(rec, irec, counts, p0, h, w, zbuf)
    if ncross:  # rare: their boxes come from the part in front of the near plane
        corners, view, tid = _sorted_corners(order[boxed:kept], q, n, nrows, r0)
        _rasterize_records(*(src[:_SETUP_ROWS].index_select(1, c) for c in corners), view, tid, h, w, zbuf)


def floordiv(a: torch.Tensor, d: int) -> torch.Tensor:
    """``a // d`` of a non-negative integer tensor by a positive int ``d``, ``a + d < 2**53`` (same dtype).

    Compiled, through float64: Inductor's vectorised int64 division by a size it does not know
    is a scalar loop (5-10% slower compiled triangle set-up); a float64 quotient, correctly
    rounded, stays below the next integer when ``a + d < 2**53``, so its truncation is exact.
    """
    if torch.compiler.is_compiling():
        return (a.to(torch.float64) / d).to(a.dtype)
    if d & (d - 1) == 0:  # eager, by a power of two (image sizes, as a rule): a shift, ~6x faster, exact
        return a >> (d.bit_length() - 1)
    return a // d


def _quad_base(q, n: int, nrows: int):
    """View and lattice index of corner v00 in the block's ``(B, R+1, n+1)`` lattice of quads
    ``q = (view R + i) n + j``."""
    vi = floordiv(q, n)
    view = floordiv(vi, nrows)
    return view, (vi + view) * (n + 1) + (q - vi * n)


def _sorted_corners(order, q, n: int, nrows: int, r0: int):
    """Lattice indices of the corners (see grid.py: (v00, v01, v10) for half 0, (v01, v11, v10)
    for half 1), view and recorded id of the triangles ``order`` of a block: indices into
    ``(B, 2, R, n)`` (``q`` None) or into ``(2, Q)`` over the kept quads ``q``."""
    if q is None:  # order = (2 view + half) R n + i n + j: two divisions, not four (eager, a block of
        # the default scene, 123,000 triangles: 1.7 ms, not 2.6)
        g = floordiv(order, nrows * n)  # 2 view + half
        ij = order - g * (nrows * n)  # i n + j within the block
        half, view = g & 1, g >> 1
        base = view * ((nrows + 1) * (n + 1)) + ij + floordiv(ij, n)  # (view (R+1) + i) (n+1) + j
    else:
        nq = q.shape[0]
        half = floordiv(order, nq)
        qq = q.index_select(0, order - half * nq)  # (view R + i) n + j
        view, base = _quad_base(qq, n, nrows)
        ij = qq - view * (nrows * n)  # i n + j within the block
    corners = (base + half, base + 1 + half * (n + 1), base + (n + 1))
    return corners, view, 2 * (ij + r0 * n) + half


@maybe_compiled
def _setup_sorted(src, order, q, n: int, nrows: int, r0: int, h: int, w: int, vertex_major: bool = False):
    """:func:`_setup` of the triangles ``order`` of a block (see :func:`_sorted_corners`), their
    corners gathered from the block's vertex records ``src (9, V)`` (compiled, in the same pass),
    or with ``vertex_major`` from their vertex-major copy ``src (V, 8)``: compiled on the CPU,
    Inductor gathers element by element, and a corner's 7 values then share a cache line
    instead of lying on 7 (the set-up of the default scene 1.27x faster, same records).

    Also returns the corners' indices: compiled, Inductor then computes them once, instead of
    once in each of its loops over the triangles (set-up 1.25x faster)."""
    corners, view, tid = _sorted_corners(order, q, n, nrows, r0)
    if vertex_major:
        recs = [src.index_select(0, c).t() for c in corners]
    else:
        recs = [src[:_SETUP_ROWS].index_select(1, c) for c in corners]
    rec, irec = _setup.eager(*recs, view, tid, h, w)
    return (rec, irec) + corners


@maybe_compiled
def _classes_at(src, q, lut, n: int, nrows: int, w: int, h: int):
    """``(2, Q)`` :func:`_grid_classes` (with the pre-test) of the quads ``q`` of a block, their
    corners gathered from the block's vertex records ``src (9, V)``."""
    base = _quad_base(q, n, nrows)[1]
    corners = (base, base + 1, base + (n + 1), base + (n + 2))
    return torch.stack(_grid_classes.eager(*(src.index_select(1, c) for c in corners), lut, w, h, True))


def _class_table(device) -> torch.Tensor:
    """``(3 * 18 * 18,)`` uint8: the class of a triangle by (state, box columns, box rows), columns
    and rows clamped to [0, 17]; state 0: all corners in front, 1: dropped, 2: crossing the
    near plane (see :func:`_grid_classes`)."""
    t = _CLASS_TABLES.get(device)
    if t is None:
        nc = torch.arange(18).repeat_interleave(18)
        nr = torch.arange(18).repeat(18)
        boxed = _classify(nr, nc, torch.ones_like(nr, dtype=torch.bool))
        t = torch.cat([boxed, torch.full_like(boxed, _DROPPED), torch.full_like(boxed, _CROSS)])
        t = _CLASS_TABLES[device] = t.to(device=device, dtype=torch.uint8)
    return t


_CLASS_TABLES: dict = {}


@maybe_compiled
def _quad_keep(vrec: torch.Tensor, w: int, h: int) -> torch.Tensor:
    """``(B, R, n)`` uint8, 1 where the quad's box of pixel centres (from its corners' spans) is not empty,
    or the quad crosses the near plane."""
    def corners(row):
        v = vrec[row]
        return v[:, :-1, :-1], v[:, :-1, 1:], v[:, 1:, :-1], v[:, 1:, 1:]

    def lo(row):
        a, b, c, d = corners(row)
        return torch.minimum(torch.minimum(a, b), torch.minimum(c, d))

    def hi(row):
        a, b, c, d = corners(row)
        return torch.maximum(torch.maximum(a, b), torch.maximum(c, d))

    f = [_front(x) for x in corners(_VW)]
    front_all = f[0] & f[1] & f[2] & f[3]
    front_any = f[0] | f[1] | f[2] | f[3]
    box = (hi(_CHI).clamp(max=w - 1) >= lo(_CLO).clamp(min=0)) & (hi(_RHI).clamp(max=h - 1) >= lo(_RLO).clamp(min=0))
    keep = (front_all & box) | (front_any & ~front_all)
    if torch.compiler.is_compiling():  # Inductor's CPU stores of bools are ~10x slower than of floats
        return keep.to(vrec.dtype).to(torch.uint8)
    return keep.view(torch.uint8)


@maybe_compiled
def _grid_classes(v00, v01, v10, v11, lut, w: int, h: int, pretest: bool = True) -> tuple:
    """Size classes (uint8, the shape of the records' trailing dimensions) of triangle half 0
    and half 1 of quads with corner vertex records ``v00 .. v11 (9, ...)``: :func:`_classify`
    of its box of pixel centres where its corners are all in front of the near plane,
    ``_CROSS`` where it crosses the plane, ``_DROPPED`` where it is behind or its box holds no
    centre -- the class :func:`_classify` gives the box :func:`_setup` records (``lut``:
    :func:`_class_table`).

    With ``pretest``, a triangle whose box holds one centre (most of them on fine grids), or
    compiled one row or one column of at most :data:`_PRETEST_LINE` centres, is also tested
    against those centres in screen space, from the corners' pixel coordinates, and dropped
    when outside all of them by more than a margin far above float32 rounding -- a
    conservative cull; the exact homogeneous test decides every triangle kept
    (:func:`_outside_line_box`).
    """
    vs = (v00, v01, v10, v11)
    out = []
    for k in ((0, 1, 2), (1, 3, 2)):  # the corners of half 0 and half 1
        a, b, c = (vs[m] for m in k)
        fa, fb, fc = _front(a[_VW]), _front(b[_VW]), _front(c[_VW])
        f_all = fa & fb & fc
        cross = (fa | fb | fc) & ~f_all
        c0, c1, r0, r1 = _corner_span(a, b, c)
        c0, c1, r0, r1 = c0.clamp(0, w - 1), c1.clamp(max=w - 1), r0.clamp(0, h - 1), r1.clamp(max=h - 1)
        nc, nr = (c1 - c0 + 1).clamp(0, 17), (r1 - r0 + 1).clamp(0, 17)  # 17: past the largest level
        drop = ~f_all
        if pretest:  # the box's centres against the triangle, in pixel units, where the box is a line
            # eager, the single centres only: testing lines costs its ops on every kept quad, more than
            # the set-up they save (1000x1000 grid 8% slower); compiled, they are a few more flops
            # in the same loop (5% faster)
            line = _PRETEST_LINE if torch.compiler.is_compiling() else 1
            drop = drop | _outside_line_box(a, b, c, c0, r0, nc, nr, line)
        # one look-up for the class: (state: 0 boxed, 1 dropped, 2 crossing) x box columns x box rows
        state = drop.to(nc.dtype) + cross.to(nc.dtype)  # crossing => not all in front => dropped too
        idx = ((state * 18 + nc) * 18 + nr).long()
        out.append(lut.index_select(0, idx.reshape(-1)).view(idx.shape))
    return out[0], out[1]


#: longest box of one row or column whose centres :func:`_grid_classes` pre-tests when compiled
#: (1000x1000 grid, 4 views at 512x512: 2 or 3 centres 5% faster than 1, 4 centres 2%)
_PRETEST_LINE = 3


def _outside_line_box(a, b, c, c0, r0, nc, nr, line: int):
    """1 (bool) where a triangle (corner records ``a, b, c``) whose box of centres is one row or one
    column of at most ``line`` centres (``c0, r0``: its first; ``nc x nr``) clearly misses every
    one of them, in screen space: each centre lies clearly on both sides of some edges (a margin
    far above float32 rounding). Conservative: the exact homogeneous test decides the rest."""
    fx = [x[_FX] - c0 for x in (a, b, c)]
    fy = [x[_FY] - r0 for x in (a, b, c)]
    extent = torch.maximum(nc, nr)
    miss = (torch.minimum(nc, nr) == 1) & (extent <= line)
    along_x = (nc > 1).to(fx[0].dtype) if line > 1 else None  # 1: the centres run along the row
    for k in range(line):
        dx = [x - k * along_x for x in fx] if k else fx
        dy = [y - k * (1 - along_x) for y in fy] if k else fy
        size = [p.abs() + q.abs() for p, q in zip(dx, dy)]
        pos = neg = None
        for u, v in ((0, 1), (1, 2), (2, 0)):  # the centre clearly on both sides of some edges: outside
            e = dx[u] * dy[v] - dy[u] * dx[v]
            # relative margin 1e-3 (the exact test decides everything within it)
            m = 1e-3 * size[u] * size[v]
            p, q = e > m, e < -m
            pos, neg = (p, q) if pos is None else (pos | p, neg | q)
        outside = pos & neg
        miss = miss & (outside | (extent <= k)) if k else miss & outside  # centres past the box: missed
    return miss


def resolve(zbuf: torch.Tensor, b: int, h: int, w: int):
    """``(tri_id (B, H, W) int64 with -1 where empty, mask (B, H, W) bool)``."""
    mask = zbuf != EMPTY
    tid = torch.where(mask, zbuf & 0xFFFFFFFF, torch.full_like(zbuf, -1))
    return tid.view(b, h, w), mask.view(b, h, w)


def barycentrics(tri: torch.Tensor, px: torch.Tensor, py: torch.Tensor):
    """Perspective-correct barycentrics ``(..., 3)`` and eye depth ``(...)`` at NDC ``(px, py)``.

    ``tri (..., 3, 3)`` clip-space (x, y, w) of the triangle covering each pixel.
    """
    e, det = edge_functions(tri)
    bk = e[..., 0] * px[..., None] + e[..., 1] * py[..., None] + e[..., 2]
    s = bk.sum(-1)
    s = torch.where(s == 0, torch.ones_like(s), s)
    lam = bk / s[..., None]
    return lam, det / s


def rasterize(verts: torch.Tensor, faces: torch.Tensor, cameras, triangle_chunk: int = 1 << 18) -> Fragments:
    """Rasterize a triangle mesh for every camera (the general entry point).

    Args:
        verts: ``(V, 3)`` or ``(1 or B, V, 3)`` world positions.
        faces: ``(F, 3)`` int64 vertex indices.
        cameras: a :class:`~texrelief.cameras.Cameras` of B views.

    Returns:
        :class:`Fragments` with ``(B, H, W)`` fields.

    Example:
        >>> from texrelief.cameras import Cameras
        >>> v = torch.tensor([[-1., 0, -1], [1, 0, -1], [0, 0, 1]])
        >>> cams = Cameras.look_at((0, 3, 0), up=(0, 0, -1), width=8, height=6)
        >>> rasterize(v, torch.tensor([[0, 1, 2]]), cams).tri_id.shape
        torch.Size([1, 6, 8])

    A :class:`~texrelief.TexreliefError` names the argument that is not as above (a dtype other
    than float32 / float64, a vertex batch other than 1 or B, a face index outside ``[0, V)``).
    """
    verts, faces = _check_mesh(verts, faces, cameras)
    b = len(cameras)
    h, w = cameras.height, cameras.width
    if faces.shape[0] == 0:  # nothing to draw
        return Fragments(torch.full((b, h, w), -1, dtype=torch.int64, device=verts.device),
                         verts.new_zeros(b, h, w, 3), verts.new_zeros(b, h, w),
                         torch.zeros(b, h, w, dtype=torch.bool, device=verts.device))
    mats = cameras.full_matrix().to(verts.dtype)
    m = mats[:, None, [0, 1, 3]]  # (B, 1, 3, 4): rows x, y, w of clip space
    # multiplied out (no einsum / matrix product: TF32 or bfloat16 where a script allows them, see
    # Cameras.full_matrix)
    clip = (verts[..., None, 0] * m[..., 0] + verts[..., None, 1] * m[..., 1] + verts[..., None, 2] * m[..., 2]
            + m[..., 3])  # (B, V, 3)
    zbuf = new_zbuffer(b, h, w, verts.device)
    with torch.inference_mode():  # (see rasterize_grid; the barycentrics below keep their gradient)
        for f0 in range(0, faces.shape[0], triangle_chunk):
            f = faces[f0:f0 + triangle_chunk]
            rasterize_clip(clip[:, f], h, w, zbuf, id_offset=f0)
    tid, mask = resolve(zbuf, b, h, w)
    safe = tid.clamp(min=0)
    tri = torch.gather(clip, 1, faces[safe.view(b, -1)].view(b, -1, 1).expand(-1, -1, 3)).view(b, h, w, 3, 3)
    xs, ys = pixel_centre_ndc(torch.arange(w, device=verts.device), torch.arange(h, device=verts.device), w, h,
                              verts.dtype)
    lam, depth = barycentrics(tri, xs.view(1, 1, w).expand(b, h, w), ys.view(1, h, 1).expand(b, h, w))
    m = mask[..., None]
    return Fragments(tid, torch.where(m, lam, torch.zeros_like(lam)), torch.where(mask, depth, torch.zeros_like(depth)),
                     mask)


def _check_mesh(verts, faces, cameras) -> tuple:
    """:func:`rasterize`'s arguments checked: ``verts (Bv, V, 3)`` float32/float64 with Bv 1 or
    B, ``faces (F, 3)`` integer indices in ``[0, V)`` (as int64)."""
    if not isinstance(cameras, Cameras):
        raise TexreliefError(f"rasterize(): cameras must be a Cameras, got {type(cameras).__name__}")
    if not isinstance(verts, torch.Tensor) or verts.dim() not in (2, 3) or verts.shape[-1] != 3:
        got = tuple(verts.shape) if isinstance(verts, torch.Tensor) else type(verts).__name__
        raise TexreliefError(f"rasterize(): verts must be a (V, 3) or (B, V, 3) tensor, got {got}")
    if verts.dtype not in (torch.float32, torch.float64):
        raise TexreliefError(f"rasterize(): verts must be float32 or float64, got {verts.dtype} (the edge "
                             "functions and depths need float32 at least)")
    if verts.dim() == 2:
        verts = verts[None]
    if verts.shape[0] not in (1, len(cameras)):
        raise TexreliefError(f"rasterize(): verts has a batch of {verts.shape[0]} but cameras has "
                             f"{len(cameras)} views (expected 1 or {len(cameras)})")
    if not isinstance(faces, torch.Tensor) or faces.dim() != 2 or faces.shape[1] != 3:
        got = tuple(faces.shape) if isinstance(faces, torch.Tensor) else type(faces).__name__
        raise TexreliefError(f"rasterize(): faces must be an (F, 3) tensor, got {got}")
    if faces.dtype.is_floating_point or faces.dtype.is_complex or faces.dtype == torch.bool:
        raise TexreliefError(f"rasterize(): faces must be integer vertex indices, got {faces.dtype}")
    if faces.shape[0]:
        lo, hi = int(faces.min()), int(faces.max())
        if lo < 0 or hi >= verts.shape[1]:
            bad = lo if lo < 0 else hi
            raise TexreliefError(f"rasterize(): faces holds vertex index {bad}, outside [0, {verts.shape[1]}) "
                                 f"(verts has {verts.shape[1]} vertices)")
    return verts, faces.to(device=verts.device, dtype=torch.int64)
