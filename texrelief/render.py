"""The render entry point: the chain of the stages, in chunks of views.

grid (displace) -> rasterize -> G-buffer -> parallax (+ discard) -> maps ->
shading normal -> Phong. See SCENE.md for every convention.
"""
from __future__ import annotations

import contextlib
from dataclasses import dataclass

import torch

from . import _compile
from ._checks import TexreliefError, check_range, usable_device
from ._compile import compiling
from .allocator import release_free_memory
from .cameras import Cameras
from .gbuffer import GBuffer, Surface, grid_surface, per_pixel
from .grid import LAZY_VERTICES, Heightfield, make_heightfield, vertex_normals
from .parallax import inside_unit_square, parallax_uv, tangent_view
from .mipmap import build_mips, lod_from_derivatives, sample_anisotropic, sample_trilinear
from .raster import _quads_per_block, _triangles_per_block, fine_grid, rasterize_grid
from .sampling import PaddedMap, PointSampler, aligned_channels, prepare, prepare_packed
from .scene import MAX_MAGNITUDE, Scene, check_lights
from .shading import shade_pixels
from .shadows import shadow_factor, tangent_light

#: most trilinear taps along a footprint with ``filtering: anisotropic`` (as a 8x anisotropic filter)
ANISOTROPY = 8
#: pixels (views x H x W) shaded at once on a CPU when ``batch_size`` is not given (working set
#: in cache, peak memory under 2x the returned buffers); on CUDA :data:`PIXELS_PER_CHUNK_CUDA`.
#: With more threads, a batch of at least 4 such chunks per thread gets chunks that many times
#: larger: on 2 threads, 32 views of the default scene in chunks of 8 views take 7-9% less time
#: than in chunks of 4 (eager and compiled) and peak memory stays 1.6x the returned buffers;
#: smaller batches keep the one-thread chunks (with half the batch in flight the peak passes 2x).
#: Eager, such batches now render their one-thread chunks in threads instead (see
#: :data:`CHUNK_WORKERS_MIN_CHUNKS`): the wider chunks are for compiled renders and gradients
PIXELS_PER_CHUNK = 1 << 18
#: On CUDA, 256 views at 256x256: a chunk's kernels hardly grow with its views (each is a few
#: microseconds of launch): a 256-view call of the default scene launches 1,806 (14,026 in chunks
#: of 64 views, 2**22 pixels; see raster.MIN_DENSE_CANDIDATES_CUDA), at a peak of 1.5x its
#: returned buffers (1.66 GB for 1.10; 1.1x before), both on tests/fake_cuda.py's emulated GPU
PIXELS_PER_CHUNK_CUDA = 1 << 24
#: compiled on a CPU, chunks up to this many pixels, still 2 or more per batch: a compiled chunk
#: holds fewer temporaries (fused), and each pays a fixed cost of Dynamo calls (a 32-layer march,
#: ~33 a chunk). 16 views of the default scene in chunks of 8 against 4 (AMD machine): x0.98 on one
#: thread, x0.93 on two; 32-layer occlusion x0.89 / x0.83; peak 1.78x / 1.85x the returned buffers
#: (1.66x / 1.63x in chunks of 4); chunks of 16 views passed 2x (2.22x). Not for fine grids (see
#: raster.fine_grid): the 1000x1000 grid, 4 views at 512x512, in chunks of 2 was x0.98 at a peak of
#: 1.85x against 1.42x
PIXELS_PER_CHUNK_COMPILED = 1 << 19
#: working bytes per pixel of a chunk in flight, per byte of the dtype (z-buffer, the drawn pixels'
#: surface and shading temporaries; measured peak over several scenes, rounded up)
_WORK_FLOATS = 32
#: fixed working set: one block of triangles and one block of candidate pixels (compiled on a CPU,
#: also the z-buffers drawn ahead, :data:`RASTER_AHEAD_PIXELS` of them, 8 MB, and their block: a
#: coarse grid has fewer than H W / 2 triangles a view, so under 2^19 triangles, ~48 MB of records)
_FIXED_BYTES = 128 << 20


def available_memory(device) -> int:
    """Free memory of ``device`` in bytes: MemAvailable on Linux CPUs (8 GiB where unknown); on
    CUDA cudaMemGetInfo's free memory plus what torch's caching allocator holds unused (free to
    torch, not to the driver)."""
    device = torch.device(device)
    if device.type == "cuda":
        held = torch.cuda.memory_reserved(device) - torch.cuda.memory_allocated(device)
        return int(torch.cuda.mem_get_info(device)[0]) + max(0, int(held))
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return 8 << 30


def lazy_heights(scene: Scene) -> bool:
    """Whether a render of ``scene`` keeps no heightfield (see :class:`~texrelief.grid.Heightfield`):
    its heights (one lattice per map of a batched material) would be more than
    :data:`~texrelief.grid.LAZY_VERTICES` floats. Its geometry normals, if any, are then not
    stored either: they are computed at the drawn triangles' corners."""
    mat = scene.material
    return (scene.grid + 1) ** 2 * mat.batch_size > LAZY_VERTICES


def estimate_memory(scene: Scene, cameras: Cameras, batch_size: int, dtype=torch.float32, outputs=None,
                    lattices: int | None = None, workers: int = 1) -> dict:
    """Bytes a render needs: ``outputs`` (all views; of the buffers named in ``outputs``, as
    :func:`render` takes it), ``maps_and_grid``, ``chunk`` (the chunks in flight: ``workers`` of
    them, see :data:`CHUNK_WORKERS_MIN_CHUNKS`) and their ``total``. ``lattices``: the displaced
    grids stored (default: one a material element; :func:`render`'s ``view_height_scales``
    stores one a view)."""
    floats = sum(max(_FIELDS[f], 1) for f in _outputs(outputs) if f != "mask")
    fb = torch.finfo(dtype).bits // 8
    hw = cameras.width * cameras.height
    b = len(cameras)
    mat = scene.material
    maps = sum(getattr(mat, n)[0].numel() * mat.batch_size for n in ("albedo", "height", "normal", "ao")) * fb * 2
    lattice = (scene.grid + 1) ** 2 * fb * ((lattices or mat.batch_size) if scene.displaced else 1)
    if lazy_heights(scene):  # no heights (nor normals) kept; a block of rows at a time is in the chunk's fixed bytes
        lattice = 0
    elif scene.normal == "geometry" and scene.displaced:
        lattice *= 4
    out_bytes = b * hw * (floats * fb + 1)
    samples = scene.samples
    chunk = (min(batch_size, b) * hw * fb * (_WORK_FLOATS + (2 * floats if samples > 1 else 0)) + _FIXED_BYTES) * workers
    return {"outputs": out_bytes, "maps_and_grid": maps + lattice, "chunk": chunk,
            "total": out_bytes + maps + lattice + chunk}


def plan_batch(scene: Scene, cameras: Cameras, max_memory: int | None, dtype=torch.float32,
               batch_size: int | None = None, outputs=None, budget: str | None = None,
               compile: bool = False, lattices: int | None = None) -> int:
    """Views per chunk that keep :func:`estimate_memory` under ``max_memory`` bytes (``compile``:
    for a compiled render, whose default chunks on a CPU are wider, see
    :data:`PIXELS_PER_CHUNK_COMPILED`).

    Raises :class:`~texrelief.TexreliefError` saying what to lower when even one view
    per chunk does not fit (``budget``: what the limit is, for that message; default
    ``max_memory``).
    """
    hw = cameras.height * cameras.width
    b = len(cameras)
    if batch_size is not None:
        bs = batch_size
    elif cameras.eye.device.type == "cpu":
        bs = max(1, PIXELS_PER_CHUNK // hw)
        wider = max(1, PIXELS_PER_CHUNK * torch.get_num_threads() // hw)
        bs = max(bs, min(wider, b // 4))  # more threads: wider chunks, still 4 or more per batch
        if compile and not fine_grid(scene.grid, cameras.height, cameras.width):
            bs = max(bs, min(PIXELS_PER_CHUNK_COMPILED // hw, b // 2))
    else:
        bs = max(1, PIXELS_PER_CHUNK_CUDA // hw)
    bs = min(bs, b)
    if max_memory is None:
        return bs
    while bs > 1 and estimate_memory(scene, cameras, bs, dtype, outputs, lattices)["total"] > max_memory:
        bs //= 2
    est = estimate_memory(scene, cameras, bs, dtype, outputs, lattices)
    if est["total"] > max_memory:
        gib = 1 << 30
        raise TexreliefError(
            f"render(): needs about {est['total'] / gib:.2f} GiB (buffers returned {est['outputs'] / gib:.2f} GiB, "
            f"maps and grid {est['maps_and_grid'] / gib:.2f} GiB, one view in flight {est['chunk'] / gib:.2f} GiB) "
            f"but {budget or 'max_memory'} is {max_memory / gib:.2f} GiB: lower the number of views per call, "
            "the image size, image.samples or the grid, return fewer buffers (outputs=)"
            + (", or raise --max-memory" if budget is None else ""))
    return bs


@dataclass(frozen=True)
class RenderResult:
    """The outputs of :func:`render` for B views (SCENE.md, "Buffers").

    ``rgb`` and ``mask`` are always there; a buffer left out of ``render(..., outputs=)`` is None.

    Attributes:
        rgb: ``(B, 3, H, W)`` shaded colour in [0, 1]; the background where not drawn.
        mask: ``(B, H, W)`` bool, the surface is drawn (after parallax discard).
        depth: ``(B, H, W)`` eye-space distance along the viewing axis; 0 where not drawn.
        position: ``(B, 3, H, W)`` world point drawn; 0 where not drawn.
        normal: ``(B, 3, H, W)`` world shading normal; 0 where not drawn.
        uv: ``(B, 2, H, W)`` texture coordinates used to fetch the maps (uv'); 0 where not drawn.
        albedo: ``(B, 3, H, W)`` albedo fetched at uv; 0 where not drawn.
        ao: ``(B, H, W)`` ambient occlusion used on the ambient term (1 when AO is off); 0 where not drawn.
        gbuffer: the raw :class:`~texrelief.gbuffer.GBuffer` (before parallax), channels-last
            (with ``samples > 1``: that of the first sample).
        coverage: ``(B, H, W)`` fraction of the pixel's samples that are drawn (``mask`` as 0 / 1
            with one sample per pixel; with ``samples > 1`` the float buffers are the mean over
            the drawn samples, rgb the mean over all).
    """

    rgb: torch.Tensor
    mask: torch.Tensor
    depth: torch.Tensor | None = None
    position: torch.Tensor | None = None
    normal: torch.Tensor | None = None
    uv: torch.Tensor | None = None
    albedo: torch.Tensor | None = None
    ao: torch.Tensor | None = None
    gbuffer: GBuffer | None = None
    coverage: torch.Tensor | None = None

    def __len__(self) -> int:
        return self.rgb.shape[0]

    def numpy_buffers(self) -> dict:
        """The page's ``buffers.npz`` arrays: float32, channels-last ``(B, H, W, C)`` (those of
        them that were rendered)."""
        def hwc(t):
            return t.permute(0, 2, 3, 1).detach().to("cpu", torch.float32).numpy()

        def flat(t):
            return t.detach().to("cpu", torch.float32).numpy()
        mask = self.coverage if self.coverage is not None else self.mask
        out = {"rgb": hwc(self.rgb), "mask": flat(mask)}
        for name, conv in (("depth", flat), ("normal", hwc), ("uv", hwc), ("position", hwc)):
            if getattr(self, name) is not None:
                out[name] = conv(getattr(self, name))
        return out


@contextlib.contextmanager
def _flush_denormals():
    """Flush denormals to zero during the render (5-25x slow paths on CPUs), then turn it off again
    (torch has no getter for the previous state; it is off unless a program turned it on)."""
    prev = torch.set_flush_denormal(True)
    try:
        yield
    finally:
        if prev:
            torch.set_flush_denormal(False)


#: lattice vertices up to which a material keeps its heightfield for the next render (a
#: 1000 x 1000 grid's is 4 MB, a 10000 x 10000 one's 400 MB: made again each render)
HEIGHTFIELD_KEPT = 1 << 21


class _Prepared:
    """Per-render state shared by every chunk: padded maps, heightfield, vertex normals."""

    def __init__(self, scene: Scene, device, dtype, height_scales: list | None = None, view_lights: list | None = None):
        mat = scene.material.to(device=device, dtype=dtype)  # (the material itself where it is there already)
        self.flip_green = mat.flip_green
        self.view_lights = view_lights  # (render's: None, or one (kind, vector (B, 3), color (B, 3)) a light)
        # (render's view_height_scales: None, or the B scales (B, 1), for the parallax and shadow marches)
        self.view_scales = None if height_scales is None else torch.tensor(height_scales, dtype=dtype,
                                                                             device=device)[:, None]
        # the padded maps and the heightfield are kept by the material for its next render (see
        # Material._cached): a render of one view of the default scene is ~10% faster for it
        self.height = mat._cached(("height",), ("height",), lambda: prepare(mat.height))
        # maps fetched together at uv' are packed into one texture when their sizes agree
        names = ["albedo"] + (["normal"] if scene.normal == "map" else []) + (["ao"] if scene.ao else [])
        groups = []  # ([maps], [(name, first channel, channels)])
        for name in names:
            t = getattr(mat, name)
            for maps, layout in groups:
                if tuple(maps[0].shape[2:]) == tuple(t.shape[2:]) and maps[0].shape[0] == t.shape[0]:
                    layout.append((name, layout[-1][1] + layout[-1][2], t.shape[1]))
                    maps.append(t)
                    break
            else:
                groups.append(([t], [(name, 0, t.shape[1])]))
        def packed():
            if scene.filtering == "bilinear":  # packed straight into the padded texture
                return [(prepare_packed(maps, aligned_channels(sum(t.shape[1] for t in maps))), layout)
                        for maps, layout in groups]
            return [(build_mips(torch.cat(maps, 1)), layout) for maps, layout in groups]  # a mip chain per group
        self.groups = mat._cached(("maps", scene.filtering, tuple(names)), names, packed)
        nonzero = any(x != 0 for x in height_scales) if height_scales is not None else scene.height_scale != 0
        displaced = scene.displaced and nonzero and "height" in mat.given
        geometry = displaced and scene.normal == "geometry"

        # a huge grid keeps no heights (nor vertex normals): they are sampled where used (see
        # grid.Heightfield); the surface pass then computes the normals at the drawn corners
        lazy = lazy_heights(scene)
        self.lazy_normals = lazy and geometry

        def kept(scale, normals: bool):
            """The heightfield of ``scale`` (and its vertex normals), kept by the material where it may be."""
            def build():
                hf = make_heightfield(scene.grid, self.height if displaced else None, scale, device, dtype, lazy=lazy)
                return hf, (vertex_normals(hf) if normals and not lazy else None)
            if isinstance(scale, torch.Tensor) or (scene.grid + 1) ** 2 > HEIGHTFIELD_KEPT:
                return build()
            return mat._cached(("heightfield", scene.grid, displaced, normals, float(scale), lazy), ("height",), build)
        if height_scales is not None and displaced:
            # one lattice a view: the unit heights (scale 1: rows * 1.0, exact) times each view's scale,
            # the same product as each view's own render computes (rows * its scale)
            self.hf = Heightfield(scene.grid, kept(1.0, False)[0].y * self.view_scales[:, :, None])
            self.vnormals = vertex_normals(self.hf) if geometry else None
        else:
            self.hf, self.vnormals = kept(scene.height_scale, geometry)

    def heightfield(self, sl: slice) -> Heightfield:
        """The heightfield of the views ``sl`` (itself where one is shared by every view)."""
        return self.hf.of_views(sl)


def _take(pm, sl: slice):
    """The views ``sl`` of a per-view map (or of each level of a mip chain); a shared map as is."""
    if isinstance(pm, list):
        return [_take(p, sl) for p in pm]
    if pm.data.shape[0] == 1:
        return pm
    return PaddedMap(pm.data[sl], pm.h, pm.w)


def render(scene: Scene, cameras: Cameras, device=None, dtype=None, batch_size: int | None = None,
           keep_gbuffer: bool = False, progress=None, compile: bool = False,
           max_memory: int | None = None, outputs=None, view_lights=None,
           view_height_scales=None) -> RenderResult:
    """Render every camera of ``cameras`` of ``scene``.

    Args:
        scene: the :class:`~texrelief.scene.Scene` (its material's device and dtype by default).
        cameras: B views; the material must have 1 or B elements.
        device, dtype: override the material's; dtype float32 or float64 (a
            :class:`~texrelief.TexreliefError` names any other, and a device torch cannot use).
        batch_size: views rendered at once (default: :data:`PIXELS_PER_CHUNK` pixels per chunk
            on a CPU, wider with more threads for large batches and compiled, :data:`PIXELS_PER_CHUNK_CUDA`
            on CUDA). Eager on a CPU with several torch threads, a batch of 4 or more such chunks
            renders them in as many threads of one torch thread each (:data:`CHUNK_WORKERS_MIN_CHUNKS`;
            each view then its one-thread render bit for bit), unless a gradient is asked for.
        keep_gbuffer: also return the raw G-buffer.
        progress: optional callable ``progress(done_views, total_views)``, called after each
            chunk of views (once, with ``(B, B)``, where they are rendered in one chunk).
        compile: run the hot stages through ``torch.compile`` (see :mod:`texrelief._compile`;
            the first call compiles for tens of seconds).
        max_memory: memory budget in bytes: views are split into smaller chunks to stay under it,
            or a :class:`~texrelief.TexreliefError` says what to lower (see :func:`estimate_memory`).
            Default: the memory :func:`available_memory` finds on ``device`` when the render is called
            (the default chunks, split further only where they would not fit).
        outputs: the buffers to return besides ``rgb`` and ``mask`` (names of
            :class:`RenderResult` fields: ``depth``, ``position``, ``normal``, ``uv``, ``albedo``,
            ``ao``, ``coverage``); default all. The others are None, neither written nor held in
            memory (the image alone: ``outputs=()``).
        view_lights: the lights of each view, in place of ``scene.lights``: B sequences of
            :class:`~texrelief.scene.Light`, as many in each, light k of the same type in every
            view (so that views lit differently still render in one call; a dataset's samples
            each with its own light, for one).
        view_height_scales: the height scale of each view, in place of ``scene.height_scale``: B
            numbers >= 0, each view then rendered as with its own as the scene's, bit for bit
            (a view of 0 among others: to float rounding with ``normal: geometry``): its displaced
            grid, its parallax and its self-shadowing. Not for displaced grids whose B lattices
            would be more than :data:`~texrelief.grid.LAZY_VERTICES` heights (a streamed grid).

    Returns:
        A :class:`RenderResult` on the scene's device and dtype.

    Example:
        >>> from texrelief import Scene, Cameras, Material
        >>> scene = Scene(material=Material.neutral(), grid=4)
        >>> render(scene, Cameras.orbit(2, width=16, height=12)).rgb.shape
        torch.Size([2, 3, 12, 16])
    """
    if not isinstance(scene, Scene):
        raise TexreliefError(f"render(): scene must be a Scene, got {type(scene).__name__}")
    if not isinstance(cameras, Cameras):
        raise TexreliefError(f"render(): cameras must be a Cameras, got {type(cameras).__name__}")
    device = usable_device(device if device is not None else scene.material.device, "render()")
    given, dtype = dtype, dtype or scene.material.dtype
    if dtype not in (torch.float32, torch.float64):
        raise TexreliefError(
            f"render(): dtype must be torch.float32 or torch.float64, got {dtype}"
            + (" (the material's; pass dtype=torch.float32)" if given is None else "")
            + ": the rasterizer's pixel indices and depths need float32 at least; render in float32 and "
              "convert the result (e.g. result.rgb.half())")
    b = len(cameras)
    m = scene.material.batch_size
    if m not in (1, b):
        raise TexreliefError(f"render(): cameras has {b} views but material has {m} (expected 1 or {b})")
    given = cameras
    cameras = cameras.to(device=device, dtype=dtype)
    if cameras.dtype == given.dtype:  # (checked once more, unless a dtype change just did: their
        cameras._check()              # tensors may have been written in place since they were made)
    if batch_size is not None and batch_size < 1:
        raise TexreliefError(f"render(): batch_size must be >= 1, got {batch_size}")
    fields = _outputs(outputs)
    lights = None if view_lights is None else _view_lights(view_lights, b, device, dtype)
    scales = None if view_height_scales is None else _view_height_scales(view_height_scales, scene, b)
    lattices = b if scales is not None and scene.displaced else None  # (one displaced grid a view)
    workers, per = _chunk_workers(scene, cameras, device, compile, batch_size)
    if workers > 1:  # (each thread's chunks of one-thread size, all of them in flight within the budget)
        budget = max_memory if max_memory is not None else available_memory(device)
        if estimate_memory(scene, cameras, per, dtype, fields, lattices, workers)["total"] > budget:
            workers = 1
        else:
            batch_size = per
    batch_size = plan_batch(scene, cameras, max_memory, dtype, batch_size, fields, compile=compile, lattices=lattices)
    if max_memory is None:  # no budget: still within what the device has, split or refused before any work
        free = available_memory(device)
        if estimate_memory(scene, cameras, batch_size, dtype, fields, lattices)["total"] > free:
            batch_size = plan_batch(scene, cameras, free, dtype, batch_size, fields,
                                    budget=f"the memory available on {device}", compile=compile, lattices=lattices)
    with _flush_denormals(), compiling(compile):
        prep = _Prepared(scene, device, dtype, scales, lights)
        if batch_size >= b:
            res = _render_samples(scene, prep, cameras, slice(0, b), keep_gbuffer, fields)
            if progress is not None:
                progress(b, b)
            return res
        gb = None
        ahead = _raster_ahead(scene, cameras, batch_size, device)
        if ahead and max_memory is not None and estimate_memory(scene, cameras, batch_size, dtype, fields,
                                                                lattices, workers)["total"] \
                + workers * _ahead_bytes(cameras, ahead, batch_size) > max_memory:
            ahead = 0  # (outside the plan: within the budget only where it leaves room for them)
        if workers > 1:  # (eager on a CPU: chunks in threads of one torch thread each, see CHUNK_WORKERS)
            out = {f: _new_image(f, b, cameras.height, cameras.width, dtype, device) for f in fields}
            gb = GBuffer.empty(b, cameras.height, cameras.width, dtype, device) if keep_gbuffer else None
            _render_in_workers(scene, prep, cameras, batch_size, ahead, out, gb, fields, progress, workers)
            return RenderResult(**out, gbuffer=GBuffer(**gb) if keep_gbuffer else None)
        out = None
        span = ahead or batch_size
        for g0 in range(0, b, span):  # (groups of `ahead` views: their z-buffers at once, then chunk by chunk)
            for sl, zbuf in _group_chunks(prep, cameras, g0, span, batch_size, ahead):
                if out is None:
                    # the whole result, allocated once; each chunk of views is assembled straight into
                    # its slice. Allocated after the first group's z-buffers are drawn ahead: once
                    # glibc's mmap threshold has risen (after a first render) the rasterizer's freed
                    # blocks (~60 MB for 16 views) stay in its heap, and the result then takes part of
                    # them instead of pages of its own. 16 views compiled, one thread, 6 processes
                    # each, after a trimmed heap: resident peak 1.66-1.81x the returned buffers + maps,
                    # against 1.79-2.02x allocated before (19 processes since: 1.66-2.03x, median
                    # 1.73); what the render holds at once is 1.40x either way
                    # (benchmarks/test_memory_bench.py's live_ratio), the speed the same
                    out = {f: _new_image(f, b, cameras.height, cameras.width, dtype, device) for f in fields}
                if keep_gbuffer and gb is None:  # (the whole G-buffer too, each chunk written into its slice)
                    gb = GBuffer.empty(b, cameras.height, cameras.width, dtype, device)
                _chunk_into(scene, prep, cameras, sl, out, gb, fields, zbuf)
                if progress is not None:
                    progress(sl.stop, b)
    return RenderResult(**out, gbuffer=GBuffer(**gb) if keep_gbuffer else None)  # (gb: GBuffer.empty's, filled)


def _chunk_into(scene: Scene, prep: "_Prepared", cameras: Cameras, sl: slice, out: dict, gb: dict | None,
                fields: tuple, zbuf: torch.Tensor | None = None) -> None:
    """Render the views ``sl`` into their slices of the result ``out`` (and of the G-buffer ``gb``)."""
    dest = {f: t[sl] for f, t in out.items()} if scene.samples == 1 else None
    gb_dest = {k: t[sl] for k, t in gb.items()} if gb is not None else None
    part = _render_samples(scene, prep, cameras[sl], sl, gb is not None, fields, dest, zbuf, gb_dest)
    if dest is None:
        for f in fields:
            out[f][sl] = getattr(part, f)


#: eager on a CPU with T > 1 torch threads, a batch of at least this many chunks per thread
#: renders its chunks (or its groups of chunks drawn ahead) in up to T Python threads of one torch
#: thread each, instead of one chunk at a time on T threads: torch's operations free the GIL, and
#: most of a chunk's thousands of operations, below torch's grain size, run on one thread anyway.
#: Each view is then its one-thread render, bit for bit, whatever the thread count. The default
#: scene on 2 threads (AMD machine, interleaved in one process): 16 views x0.71, 32 views x0.75, 64
#: views x0.76 against chunk after chunk; resident peak (glibc's malloc as it is, after a trimmed
#: heap, 3 processes each) 1.52-1.66x the returned buffers + maps for 16 views (1.57-1.59x chunk
#: after chunk), 1.66-1.87x for 32 (1.57-1.62x). 8 views (2 chunks, the whole batch in flight)
#: peaked at 2.33x and stay chunk after chunk. Peak memory grows by a chunk in flight a thread
#: (:func:`estimate_memory`'s ``workers``). See :func:`_chunk_workers`
CHUNK_WORKERS_MIN_CHUNKS = 2


def _chunk_workers(scene: Scene, cameras: Cameras, device, compile: bool, batch_size: int | None) -> tuple:
    """``(threads, views a chunk)``: the Python threads :func:`render` renders chunks in, and the
    chunks' one-thread size (``batch_size``, or :data:`PIXELS_PER_CHUNK` pixels). Torch's threads,
    eager on a CPU, where a batch has :data:`CHUNK_WORKERS_MIN_CHUNKS` such chunks per thread, and
    no gradient is asked for (autograd's graph is built by one thread), nor under CPU autocast;
    else 1 (chunk after chunk, on torch's threads)."""
    per = batch_size or max(1, PIXELS_PER_CHUNK // (cameras.height * cameras.width))
    t = torch.get_num_threads()
    if t < 2 or compile or torch.device(device).type != "cpu" or lazy_heights(scene) or _autocast_on():
        return 1, per
    if torch.is_grad_enabled() and _any_requires_grad(scene, cameras):
        return 1, per
    chunks = -(-len(cameras) // per)
    return (min(t, chunks // CHUNK_WORKERS_MIN_CHUNKS) if chunks >= 2 * CHUNK_WORKERS_MIN_CHUNKS else 1), per


def _autocast_on() -> bool:
    """Whether the caller renders under CPU autocast (a thread's own state, not the chunk threads')."""
    try:
        return torch.is_autocast_enabled("cpu")
    except TypeError:  # (torch before 2.4)
        return torch.is_autocast_cpu_enabled()


def _any_requires_grad(scene: Scene, cameras: Cameras) -> bool:
    mat = scene.material
    tensors = [mat.albedo, mat.height, mat.normal, mat.ao, cameras.eye, cameras.target, cameras.up, cameras.fov_y,
               scene.height_scale]
    return any(isinstance(x, torch.Tensor) and x.requires_grad for x in tensors)


def _group_chunks(prep: "_Prepared", cameras: Cameras, g0: int, span: int, batch_size: int, ahead: int):
    """The chunks ``(views slice, z-buffer or None)`` of the views ``g0 .. g0 + span``: with
    ``ahead`` (= ``span``), their z-buffers drawn at once first, then each chunk's slice of them."""
    b, hw = len(cameras), cameras.height * cameras.width
    g1 = min(b, g0 + span)
    zgroup = _rasterize_views(prep, cameras[g0:g1], slice(g0, g1), ahead // batch_size) if ahead else None
    for s0 in range(g0, g1, batch_size):
        sl = slice(s0, min(g1, s0 + batch_size))
        yield sl, (zgroup[(s0 - g0) * hw:(sl.stop - g0) * hw] if ahead else None)


def _render_in_workers(scene: Scene, prep: "_Prepared", cameras: Cameras, batch_size: int, ahead: int, out: dict,
                       gb: dict | None, fields: tuple, progress, workers: int) -> None:
    """:func:`render`'s chunks (groups of ``ahead`` views drawn ahead, else single chunks) in
    ``workers`` threads of one torch thread each, into the result ``out`` (disjoint slices);
    ``progress`` after each group, in order, from the calling thread."""
    from concurrent.futures import ThreadPoolExecutor

    b = len(cameras)
    span = ahead or batch_size
    threads = torch.get_num_threads()
    # the caller's modes, a thread's own: the result made under inference mode can only be written in it
    inference, grad = torch.is_inference_mode_enabled(), torch.is_grad_enabled()

    def group(g0: int) -> None:
        torch.set_num_threads(1)  # (this thread's OpenMP count; the caller's own is left as it is)
        with torch.inference_mode(inference), torch.set_grad_enabled(grad), _flush_denormals():  # (the flag too)
            for sl, zbuf in _group_chunks(prep, cameras, g0, span, batch_size, ahead):
                _chunk_into(scene, prep, cameras, sl, out, gb, fields, zbuf)

    pool = ThreadPoolExecutor(workers, thread_name_prefix="texrelief-render")
    try:
        futures = [(g0, pool.submit(group, g0)) for g0 in range(0, b, span)]
        for g0, f in futures:
            f.result()
            if progress is not None:
                for s0 in range(g0, min(b, g0 + span), batch_size):
                    progress(min(b, s0 + batch_size), b)
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
        torch.set_num_threads(threads)  # (torch's default for new threads, which the workers set to 1)


#: the image fields of a RenderResult and their channels (0: a (B, H, W) image)
_FIELDS = {"rgb": 3, "mask": 0, "depth": 0, "position": 3, "normal": 3, "uv": 2, "albedo": 3, "ao": 0,
           "coverage": 0}


#: the buffers besides rgb and mask that ``buffers.npz`` holds (:meth:`RenderResult.numpy_buffers`;
#: coverage is its mask with several samples per pixel): ``render(..., outputs=NPZ_OUTPUTS)``
NPZ_OUTPUTS = ("depth", "normal", "uv", "position", "coverage")


def _outputs(outputs) -> tuple:
    """The fields a render returns for ``render(..., outputs=)``: rgb, mask and those asked for,
    in :data:`_FIELDS` order."""
    if outputs is None:
        return tuple(_FIELDS)
    if isinstance(outputs, str):
        outputs = [outputs]
    try:
        asked = set(outputs)
    except TypeError:
        raise TexreliefError(f"render(): outputs must be a list of buffer names, got {outputs!r}") from None
    unknown = sorted(repr(f) for f in asked if f not in _FIELDS)
    if unknown:
        raise TexreliefError(f"render(): unknown output {unknown[0]} in outputs (expected some of "
                             f"{', '.join(f for f in _FIELDS if f not in ('rgb', 'mask'))})")
    return tuple(f for f in _FIELDS if f in asked or f in ("rgb", "mask"))


def _check_per_view(values, b: int, name: str, what: str) -> None:
    """``render``'s per-view arguments: a sequence of ``b`` items (not a string)."""
    if isinstance(values, (str, bytes)) or not hasattr(values, "__len__") or len(values) != b:
        got = len(values) if hasattr(values, "__len__") else type(values).__name__
        raise TexreliefError(f"render(): {name} must hold {what} of each of the {b} views, got {got}")


def _view_height_scales(scales, scene: Scene, b: int) -> list:
    """``render``'s ``view_height_scales`` -> B floats, checked (see :func:`render`)."""
    _check_per_view(scales, b, "view_height_scales", "the height scale")
    out = [check_range(x, f"view_height_scales[{i}]", 0, MAX_MAGNITUDE) for i, x in enumerate(
        scales.tolist() if isinstance(scales, torch.Tensor) else scales)]
    if scene.displaced and (scene.grid + 1) ** 2 * b > LAZY_VERTICES:
        raise TexreliefError(f"render(): view_height_scales displaces a grid a view, of at most {LAZY_VERTICES} "
                             f"lattice heights in all; this scene's {b} displaced grids of {scene.grid} x "
                             f"{scene.grid} would be {(scene.grid + 1) ** 2 * b} (a streamed grid): render each "
                             "height scale in a call of its own, or fewer views a call")
    return [float(x) for x in out]


def _view_lights(view_lights, b: int, device, dtype) -> list:
    """``render``'s ``view_lights`` -> one ``(kind, vector (B, 3), color (B, 3))`` per light slot."""
    _check_per_view(view_lights, b, "view_lights", "the lights")
    per_view = [tuple(v) if isinstance(v, (list, tuple)) else v for v in view_lights]
    for i, v in enumerate(per_view):
        check_lights(v, f"view_lights[{i}]")
        if len(v) != len(per_view[0]) or any(a.type != c.type for a, c in zip(v, per_view[0])):
            raise TexreliefError(f"render(): view_lights[{i}] has lights "
                                 f"{[lt.type for lt in v]} but view_lights[0] has {[lt.type for lt in per_view[0]]} "
                                 "(every view needs as many lights, light k of the same type)")
    out = []
    for k, first in enumerate(per_view[0]):
        vec = [lt.as_shading()[1] for lt in (v[k] for v in per_view)]
        col = [lt.color for lt in (v[k] for v in per_view)]
        out.append((first.type, torch.tensor(vec, dtype=dtype, device=device),
                    torch.tensor(col, dtype=dtype, device=device)))
    return out


def _new_image(name: str, b: int, h: int, w: int, dtype, device) -> torch.Tensor:
    """An uninitialised image of field ``name``: ``(B, C, H, W)``, or ``(B, H, W)`` for a single
    channel (bool for the mask)."""
    c = _FIELDS[name]
    return torch.empty((b, c, h, w) if c else (b, h, w), dtype=torch.bool if name == "mask" else dtype,
                       device=device)


def sample_offsets(samples: int) -> list:
    """Sample positions in a pixel, ``(dx, dy)`` from its centre: 1 centre, 2 diagonal,
    4 the rotated grid (RGSS), n^2 a stratified n x n grid."""
    if samples == 1:
        return [(0.0, 0.0)]
    if samples == 2:
        return [(-0.25, -0.25), (0.25, 0.25)]
    if samples == 4:
        return [(-0.125, -0.375), (0.375, -0.125), (0.125, 0.375), (-0.375, 0.125)]
    k = int(round(samples ** 0.5))
    if k * k != samples:
        raise TexreliefError(f"samples: expected 1, 2 or a perfect square, got {samples}")
    return [((i + 0.5) / k - 0.5, (j + 0.5) / k - 0.5) for j in range(k) for i in range(k)]


def _render_samples(scene: Scene, prep: _Prepared, cams: Cameras, sl: slice, keep_gbuffer: bool,
                    fields: tuple, dest: dict | None = None, zbuf: torch.Tensor | None = None,
                    gb_dest: dict | None = None) -> RenderResult:
    """One chunk of views, box-filtering ``scene.samples`` samples per pixel (one sample: the
    images are written into ``dest`` when given, and ``zbuf``, when given, is the chunk's
    z-buffer, drawn ahead); the buffers ``fields`` (see :func:`_outputs`). With ``keep_gbuffer``,
    the G-buffer (of the first sample) is written into ``gb_dest`` when given."""
    offs = sample_offsets(scene.samples)
    if len(offs) == 1:
        return _render_chunk(scene, prep, cams, sl, keep_gbuffer, fields, dest, zbuf, gb_dest)
    acc = None
    gb = None
    means = [f for f in fields if f not in ("rgb", "mask", "coverage")]  # averaged over the drawn samples
    per_sample = tuple(f for f in fields if f != "coverage")  # coverage comes from the masks
    for k, (dx, dy) in enumerate(offs):
        r = _render_chunk(scene, prep, cams.with_pixel_offset(dx, dy), sl, keep_gbuffer and k == 0, per_sample,
                          gb_dest=gb_dest)
        gb = r.gbuffer if k == 0 else gb
        m = r.mask.to(r.rgb.dtype)
        cur = {"rgb": r.rgb, "cov": m, **{f: getattr(r, f) for f in means}}  # zero where not drawn
        acc = cur if acc is None else {k: acc[k] + v for k, v in cur.items()}
    n = float(len(offs))
    cov = acc["cov"]
    drawn = cov.clamp(min=1)
    out = {f: acc[f] / (drawn[:, None] if acc[f].dim() == 4 else drawn) for f in means}
    if "normal" in out:
        normal = out["normal"]
        out["normal"] = torch.where(cov[:, None] > 0, normal / normal.norm(dim=1, keepdim=True).clamp(min=1e-30),
                                    normal)
    return RenderResult(rgb=acc["rgb"] / n, mask=cov > 0, coverage=cov / n if "coverage" in fields else None,
                        gbuffer=gb, **out)


#: compiled on a CPU, the z-buffers of this many pixels of views (16 views at 256x256, 8 MB) of a
#: coarse grid are drawn in one call, in blocks as many times larger, then shaded chunk by
#: chunk: a 4-view chunk's triangles fill one block of the rasterizer, and each block pays ~40
#: compiled calls (one per size class) of Dynamo's fixed overhead (60-90 us each). The default
#: scene x0.93 compiled on one thread, x0.87 on two. Eager, see :data:`EAGER_AHEAD_MIN_CHUNKS`.
#: Fine grids (few triangles set up, see raster.fine_grid) draw chunk by chunk: 4-13% slower in
#: larger blocks
RASTER_AHEAD_PIXELS = 1 << 20
#: eager on a CPU, a batch of at least this many chunks draws two chunks' z-buffers at a time, in
#: blocks twice as large (fewer dense candidate calls, each ~130-300 us of per-op overhead). The
#: default scene on the AMD machine (interleaved in one process): 32 views x0.925 on one thread, 64
#: views x0.918 on one and x0.974 on two, at a resident peak (glibc's malloc as it is, after a
#: trimmed heap) of 1.36-1.66x (12 processes) / 1.28-1.33x / 1.49-1.51x the returned buffers + maps, against
#: 1.30-1.32x / 1.15-1.16x / 1.32-1.34x chunk by chunk. Smaller batches draw chunk by chunk: 16
#: views gained nothing on one thread (x1.025) and peaked at 1.95-2.13x, 32 views on two threads
#: (chunks of 8) x0.977 at 1.89-1.96x. Grouped by 4 chunks, the peak passed 2x (2.4x, for x0.94)
EAGER_AHEAD_MIN_CHUNKS = 8


def _raster_ahead(scene: Scene, cameras: Cameras, batch_size: int, device) -> int:
    """Views whose z-buffers :func:`render` draws at once, a multiple of ``batch_size`` (0: each
    chunk draws its own)."""
    h, w = cameras.height, cameras.width
    if torch.device(device).type != "cpu" or scene.samples != 1 or fine_grid(scene.grid, h, w):
        return 0
    if not _compile.enabled():
        return 2 * batch_size if len(cameras) >= EAGER_AHEAD_MIN_CHUNKS * batch_size else 0
    groups = min(len(cameras), RASTER_AHEAD_PIXELS // (h * w)) // batch_size
    return groups * batch_size if groups > 1 else 0


def _ahead_bytes(cameras: Cameras, ahead: int, batch_size: int) -> int:
    """What drawing ``ahead`` views' z-buffers at once adds to :func:`estimate_memory`'s total:
    their z-buffer, and blocks as many times larger as the chunks they hold (each more block
    counted as a whole :data:`_FIXED_BYTES`)."""
    return ahead * cameras.height * cameras.width * 8 + (ahead // batch_size - 1) * _FIXED_BYTES


def _rasterize_views(prep: _Prepared, cams: Cameras, sl: slice, chunks: int) -> torch.Tensor:
    """The z-buffer of the views ``sl`` (``chunks`` render chunks), the grid in blocks as large
    (in triangles and quads per view) as one chunk's."""
    hf = prep.heightfield(sl)
    dev = hf.device
    return rasterize_grid(hf, cams, triangles_per_block=chunks * _triangles_per_block(dev),
                          quads_per_block=chunks * _quads_per_block(dev))


#: a streamed grid's render (heights not kept, :func:`lazy_heights`) returns the free heap to the
#: system between its stages (:func:`~texrelief.allocator.release_free_memory`; glibc only). Each
#: stage's freed blocks are otherwise left resident, and the next stage's blocks land elsewhere in
#: the heap: the 10000x10000 grid, one 512x512 view, peaked at 1.87-2.08x its returned buffers +
#: maps resident while holding 1.49x at most. The pages are touched again (a fault each): the
#: release alone made that render ~2% slower (``compare_commits.py``), which only a render of
#: seconds can afford
STREAMED_RELEASE = True


def _render_chunk(scene: Scene, prep: _Prepared, cams: Cameras, sl: slice, keep_gbuffer: bool, fields: tuple,
                  dest: dict | None = None, zbuf: torch.Tensor | None = None, gb_dest: dict | None = None) -> RenderResult:
    hf = prep.heightfield(sl)
    vn = prep.vnormals[sl] if (prep.vnormals is not None and prep.vnormals.shape[0] > 1) else prep.vnormals
    # a streamed (lazy) grid renders for seconds: its stages hand their freed heap back to the system
    # before the next one (see STREAMED_RELEASE)
    release = release_free_memory if (hf.lazy and STREAMED_RELEASE) else (lambda: None)
    if zbuf is None:
        zbuf = rasterize_grid(hf, cams)
    release()
    surf = grid_surface(hf, vn, cams, zbuf, derivatives=scene.filtering != "bilinear", lazy_normals=prep.lazy_normals)
    del zbuf  # (drawn here: not held through the shading)
    release()
    out = shade(scene, prep, cams, surf, sl)
    release()
    gb = GBuffer.from_surface(surf, gb_dest) if keep_gbuffer else None
    parts = [surf, out]
    del surf, out  # _assemble holds the only references: it frees each source once it is scattered
    return _assemble(scene, parts, gb, fields, dest)


def shade(scene: Scene, prep: _Prepared, cams: Cameras, surf: Surface, sl: slice) -> dict:
    """Deferred shading of the drawn pixels: parallax and discard, maps, shading normal, Phong.

    Returns the per-pixel ``(N, C)`` results and ``keep (N,)`` (False where discarded).
    """
    uv = surf.uv
    eye = per_pixel(cams.eye.to(uv.dtype), surf.counts, surf.view)
    mode = scene.parallax.mode
    keep = None
    height = PointSampler(_take(prep.height, sl), surf.counts)
    # the height scale: the scene's, or each pixel's view's (N, 1) (the same float each view's own render uses)
    # (strides (1, 1): as the march's subsets of it, so that compiled samples see one layout)
    scale = scene.height_scale if prep.view_scales is None else \
        per_pixel(prep.view_scales[sl], surf.counts, surf.view).reshape(-1).unsqueeze(1)
    if mode != "none":
        v_t = tangent_view(eye, surf.position)
        uv = parallax_uv(mode, uv, v_t, height, scale=scale, layers=scene.parallax.layers,
                         min_layers=scene.parallax.min_layers)
        if scene.parallax.discard:
            keep = inside_unit_square(uv)
    maps = {}
    for pm, layout in prep.groups:
        pm = _take(pm, sl)
        if scene.filtering == "bilinear":
            vals = PointSampler(pm, surf.counts)(uv)
        elif scene.filtering == "trilinear":
            lod = lod_from_derivatives(surf.duv_dx, surf.duv_dy, pm[0].h, pm[0].w, levels=len(pm))
            vals = sample_trilinear(pm, uv, lod, surf.counts)
        else:
            vals = sample_anisotropic(pm, uv, surf.duv_dx, surf.duv_dy, ANISOTROPY, surf.counts)
        for name, c0, c in layout:
            maps[name] = vals[:, c0:c0 + c]
    albedo = maps["albedo"]
    ao = maps.get("ao")
    ph = scene.phong
    if prep.view_lights is not None:  # the lights of each view, their numbers repeated over its pixels
        lights = [(k, per_pixel(v[sl], surf.counts, surf.view), per_pixel(c[sl], surf.counts, surf.view))
                  for k, v, c in prep.view_lights]
    else:
        lights = [lt.as_shading() for lt in scene.lights]
    if _compile.enabled() and prep.view_lights is None:
        # compiled, a light's numbers go in as tensors: as Python floats in a list Dynamo would make
        # them constants of the graph and compile it again for every new light (a dataset whose
        # samples each have their own light recompiled every sample, 2.5 s, until its limit)
        lights = [(k, torch.tensor(v, dtype=uv.dtype, device=uv.device), torch.tensor(c, dtype=uv.dtype,
                                                                                      device=uv.device))
                  for k, v, c in lights]
    vis = None
    if scene.shadows.enabled:  # the relief's shadow on itself, one visibility per light
        s = scale if prep.view_scales is None else scale[:, 0]
        h_at = s * height(uv)[:, 0]
        vis = [shadow_factor(uv, h_at, tangent_light(k, v, surf.position), height, s,
                             scene.shadows.layers, scene.shadows.softness)[:, None] for k, v, _ in lights]
    # compiled, the Phong constants go in as 0-d tensors: as Python floats, each new shininess compiled
    # the shading again (its image right since shading._power's fix, but ~2.5 s a value)
    ka, kd, ks, shininess = _compile.graph_scalars((ph.ka, ph.kd, ph.ks, ph.shininess), uv.dtype, uv.device)
    rgb, n = shade_pixels(scene.normal, surf.normal, maps.get("normal"), prep.flip_green, surf.position, albedo,
                          eye, lights, ka, kd, ks, shininess, ao=ao, model=ph.model, visibility=vis)[:2]
    if ao is None:
        ao = torch.ones_like(albedo[:, :1])
    return {"rgb": rgb, "uv": uv, "normal": n, "albedo": albedo, "ao": ao, "keep": keep}


def _assemble(scene: Scene, parts: list, gb, fields: tuple = tuple(_FIELDS),
              dest: dict | None = None) -> RenderResult:
    """Scatter the drawn pixels' results into the ``(B, C, H, W)`` images ``fields`` (background
    elsewhere), into the tensors of ``dest`` when given.

    ``parts`` is ``[surface, shade()'s results]``, emptied here: where the caller keeps no other
    reference, each source is freed once it is scattered (and the surface's attributes that are no
    image at once), so the sources and the new images are not all held together (the 10000x10000
    grid, one 512x512 view: the render's peak then came here, 1.85x its buffers + maps, before)."""
    surf, out = parts
    parts.clear()
    b, h, w = surf.shape
    index, view, depth, pos = surf.index, surf.view, surf.depth, surf.position
    dt = depth.dtype
    del surf  # (its triangle ids, barycentrics and uv derivatives with it)
    keep = out["keep"]
    vals = {"rgb": out["rgb"], "position": pos, "normal": out["normal"], "uv": out["uv"], "albedo": out["albedo"],
            "depth": depth[:, None], "ao": out["ao"]}
    vals = {k: v for k, v in vals.items() if k in fields}
    del out, depth, pos
    gone = None  # the discarded pixels (parallax's discard): written, then given the background again
    if keep is not None:
        gone = (~keep).nonzero()[:, 0]
        gone = (index.index_select(0, gone), view.index_select(0, gone)) if gone.numel() else None
    # (every pixel scattered, then the few discarded ones overwritten: gathering the kept rows of
    # every buffer first cost ~0.5 ms per view and did not share the work among threads)
    dev = index.device
    hw = h * w
    dest = dest or {}
    images = {}
    # channels C -> flat position of channel 0 of each drawn (and each discarded) pixel in a
    # (B, C, H, W) image, (v C) HW + p = index + (C - 1) HW v; channel k is the same positions in the
    # image offset by k HW
    first_at, gone_at = {}, {}

    def channel0(cache: dict, pix, views, nc: int):
        at = cache.get(nc)
        if at is None:
            at = cache[nc] = pix if nc == 1 else torch.add(pix, views, alpha=(nc - 1) * hw)
        return at
    for name in list(vals):
        v = vals.pop(name)  # (the last reference, where the caller keeps none: freed after its scatter)
        img = dest.get(name)
        if img is None:
            img = _new_image(name, b, h, w, dt, dev)
        nc = max(_FIELDS[name], 1)
        planes = img.view(b, nc, hw)
        at = channel0(first_at, index, view, nc)
        flat, planar = img.view(-1), v.t()  # the planar (N, C) results are (C, N) in memory
        for k in range(nc):  # one scatter per channel, with one index for all (not an index per channel)
            # each channel's plane filled just before its scatter, so that it is still in cache then (a
            # compiled chunk's images, 8 views at 256x256, are 34 MB, this machine's whole L3): 16 views
            # compiled x0.982, eager (chunks of 4 views) the same
            planes[:, k].fill_(scene.background[k] if name == "rgb" else 0.0)  # (fill_: 2x an assigned float)
            flat[k * hw:].scatter_(0, at, planar[k])  # (scatter_: 3-5x faster than index_copy_ on CPUs)
        if gone is not None:
            back = channel0(gone_at, *gone, nc)
            for k in range(nc):
                flat[k * hw:].scatter_(0, back, float(scene.background[k]) if name == "rgb" else 0.0)
        images[name] = img
        del v, planar  # (not held while the next image is allocated)
    mask = dest.get("mask")
    mask = torch.zeros(b, h, w, dtype=torch.bool, device=dev) if mask is None else mask.fill_(False)
    mask.view(-1).scatter_(0, index, torch.ones_like(index, dtype=torch.bool))  # (2.5x faster than index_fill_)
    if gone is not None:
        mask.view(-1).scatter_(0, gone[0], False)
    cov = None
    if "coverage" in fields:
        cov = dest.get("coverage")
        cov = mask.to(dt) if cov is None else cov.copy_(mask)
    return RenderResult(mask=mask, coverage=cov, gbuffer=gb, **images)
