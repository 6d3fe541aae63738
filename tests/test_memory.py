"""Resource limits: the memory estimate, automatic chunking under a budget, and the refusal message."""
import sys

import pytest
import torch

from texrelief import Cameras, Material, Scene, TexreliefError, render
from texrelief.render import estimate_memory, plan_batch


def test_estimate_grows_with_views_pixels_and_samples():
    scene = Scene(material=Material.neutral())
    a = estimate_memory(scene, Cameras.orbit(4, width=64, height=64), 4)
    b = estimate_memory(scene, Cameras.orbit(8, width=64, height=64), 8)
    c = estimate_memory(scene, Cameras.orbit(4, width=128, height=64), 4)
    d = estimate_memory(Scene(material=Material.neutral(), samples=4), Cameras.orbit(4, width=64, height=64), 4)
    assert b["outputs"] == 2 * a["outputs"] and c["outputs"] == 2 * a["outputs"]
    assert d["chunk"] > a["chunk"]
    # the returned buffers: 17 floats and a mask byte per pixel
    assert a["outputs"] == 4 * 64 * 64 * (17 * 4 + 1)


def test_a_budget_splits_the_views_into_chunks_with_the_same_result():
    mat = Material.preset("bricks", size=32)
    scene = Scene(material=mat, grid=12)
    cams = Cameras.orbit(6, width=48, height=40)
    budget = estimate_memory(scene, cams, 3)["total"]  # room for 3 views in flight, not 6
    assert estimate_memory(scene, cams, 6)["total"] > budget
    bs = plan_batch(scene, cams, budget)
    assert bs == 3  # 6 views halved once
    a = render(scene, cams)
    b = render(scene, cams, max_memory=budget)
    assert torch.equal(a.mask, b.mask) and torch.allclose(a.rgb, b.rgb, atol=1e-6)


@pytest.mark.parametrize("threads", [1, 2, 3])
def test_default_chunks_widen_with_threads_only_for_large_batches(threads):
    """The CPU chunk is PIXELS_PER_CHUNK pixels; with T threads it is up to T times wider, but a
    batch keeps at least 4 chunks (the peak memory: with half a batch in flight it passes 2x
    the returned buffers), and it is never narrower than the one-thread chunk."""
    from texrelief.render import PIXELS_PER_CHUNK
    scene = Scene(material=Material.neutral())
    saved = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        for views, size in [(1, 256), (8, 256), (16, 256), (32, 256), (64, 256), (4, 512), (100, 64), (7, 1024)]:
            cams = Cameras.orbit(views, width=size, height=size)
            bs = plan_batch(scene, cams, None)
            one = max(1, PIXELS_PER_CHUNK // (size * size))
            assert min(one, views) <= bs <= views
            assert bs * size * size <= max(PIXELS_PER_CHUNK * torch.get_num_threads(), size * size)
            if bs > one:  # widened: 4 or more chunks in the batch
                assert views // bs >= 4
            elif torch.get_num_threads() > 1 and views >= 4 * torch.get_num_threads() * one:
                assert bs > one  # a large batch on several threads is widened
        # an explicit batch size is kept
        assert plan_batch(scene, Cameras.orbit(32, width=256, height=256), None, batch_size=3) == 3
    finally:
        torch.set_num_threads(saved)


@pytest.mark.parametrize("threads", [1, 2])
def test_compiled_chunks_are_wider_on_coarse_grids_still_two_per_batch(threads):
    """Compiled on a CPU, a coarse grid's default chunk is up to PIXELS_PER_CHUNK_COMPILED pixels
    but never more than half the batch (the peak: chunks of a whole 16-view batch passed 2x the
    returned buffers), never narrower than the eager chunk; a fine grid keeps the eager chunk; a
    budget still halves it until it fits."""
    from texrelief.raster import fine_grid
    from texrelief.render import PIXELS_PER_CHUNK_COMPILED
    coarse, fine = Scene(material=Material.neutral()), Scene(material=Material.neutral(), grid=1000)
    saved = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        for views, size in [(1, 256), (2, 256), (8, 256), (16, 256), (32, 256), (4, 512), (100, 64)]:
            cams = Cameras.orbit(views, width=size, height=size)
            eager, comp = plan_batch(coarse, cams, None), plan_batch(coarse, cams, None, compile=True)
            assert eager <= comp <= views
            if comp > eager:  # widened: within the compiled chunk, 2 or more chunks a batch
                assert comp * size * size <= PIXELS_PER_CHUNK_COMPILED and views // comp >= 2
            assert fine_grid(1000, size, size) or size == 64
            if fine_grid(1000, size, size):
                assert plan_batch(fine, cams, None, compile=True) == plan_batch(fine, cams, None)
        cams = Cameras.orbit(16, width=256, height=256)
        wide = plan_batch(coarse, cams, None, compile=True)
        assert wide == 8  # the default scene's benchmark: two chunks of 8 views (4 eager on one thread)
        budget = estimate_memory(coarse, cams, wide // 2)["total"]
        assert plan_batch(coarse, cams, budget, compile=True) == wide // 2
    finally:
        torch.set_num_threads(saved)


def test_refusal_says_what_to_lower():
    scene = Scene(material=Material.neutral())
    cams = Cameras.orbit(64, width=1024, height=1024)
    with pytest.raises(TexreliefError, match=r"needs about .* GiB .* lower the number of views per call, the image size"):
        render(scene, cams, max_memory=1 << 30)


def test_without_a_budget_the_memory_the_device_has_splits_the_views_or_refuses(monkeypatch):
    """max_memory left out: a render whose default chunks would not fit the device's available
    memory is split further (same images), and one that cannot fit at all is refused before any work,
    naming the device and its memory (not an allocation failure, or the OOM killer, half-way)."""
    R = sys.modules["texrelief.render"]  # (the package exports the function under the module's name)
    mat = Material.preset("bricks", size=32)
    scene = Scene(material=mat, grid=12)
    cams = Cameras.orbit(6, width=48, height=40)
    assert plan_batch(scene, cams, None) == 6
    free = estimate_memory(scene, cams, 3)["total"]  # room for 3 views in flight, not 6
    calls = []
    whole = render(scene, cams, progress=lambda done, total: calls.append((done, total)))
    assert calls == [(6, 6)]  # one chunk: progress is called once, at the end
    monkeypatch.setattr(R, "available_memory", lambda device: free)
    chunks = []
    split = render(scene, cams, progress=lambda done, total: chunks.append(done))
    assert chunks == [3, 6]
    assert torch.equal(whole.mask, split.mask) and torch.allclose(whole.rgb, split.rgb, atol=1e-6)
    # a budget given is the budget: the available memory is not consulted
    assert render(scene, cams, max_memory=1 << 40, progress=lambda done, total: chunks.append(-done)) is not None
    assert chunks[2:] == [-6]
    one_view = estimate_memory(scene, cams, 1)["total"]
    monkeypatch.setattr(R, "available_memory", lambda device: one_view - 1)
    with pytest.raises(TexreliefError, match=r"needs about .* GiB .* but the memory available on cpu is .* GiB: "
                                             r"lower the number of views per call"):
        render(scene, cams)


def test_a_4000_grid_renders_in_bounded_memory():
    """32M triangles streamed in row blocks: the working set stays far below the grid's size as a mesh
    (which would be ~1.5 GB of float32 corner coordinates alone)."""
    scene = Scene(material=Material.preset("stones", size=64), grid=4000)
    cams = Cameras.orbit(1, width=64, height=48)
    with open("/proc/self/clear_refs", "w") as f:
        f.write("5")  # reset the peak resident set size (Linux)
    base = _status("VmRSS:")
    res = render(scene, cams)
    peak = _status("VmHWM:") - base
    assert res.mask.any()
    assert peak < 600 << 20, f"peak {peak / 2**20:.0f} MiB"


def _status(key):
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(key):
                return int(line.split()[1]) * 1024
    pytest.skip("no /proc/self/status")


def test_a_chunk_frees_its_sources_as_its_images_are_written(monkeypatch):
    """A chunk's drawn-pixel sources (the surface's attributes, the shading's results) are freed
    while its images are written, each once it is scattered: when an image is allocated, the
    sources of the images written before it, the z-buffer and the surface's attributes that are no
    image (triangle ids, barycentrics) are gone. (The 10000x10000 grid's peak held: 1.85x -> 1.49x its
    buffers + maps.) The images are those of a render that keeps every source (keep_gbuffer)."""
    import gc
    import weakref
    rm = sys.modules["texrelief.render"]
    gbm = sys.modules["texrelief.gbuffer"]
    scene = Scene(material=Material.preset("bricks", size=32), grid=16)
    cams = Cameras.orbit(3, width=40, height=32)
    refs, seen = {}, []
    real_surface, real_shade, real_new = gbm.grid_surface, rm.shade, rm._new_image

    def surface(hf, vn, cams_, zbuf, **kw):
        refs["zbuf"] = weakref.ref(zbuf)
        s = real_surface(hf, vn, cams_, zbuf, **kw)
        for name in ("tri_id", "bary", "position", "depth"):
            refs[name] = weakref.ref(getattr(s, name))
        return s

    def shade(scene_, prep, cams_, surf, sl):
        out = real_shade(scene_, prep, cams_, surf, sl)
        for name in ("rgb", "normal"):
            refs[name] = weakref.ref(out[name])
        return out

    def new_image(name, *a):
        gc.collect()
        seen.append((name, {k: r() is None for k, r in refs.items()}))
        return real_new(name, *a)
    monkeypatch.setattr(rm, "grid_surface", surface)
    monkeypatch.setattr(rm, "shade", shade)
    monkeypatch.setattr(rm, "_new_image", new_image)
    got = render(scene, cams, batch_size=3)  # one chunk: its images are allocated in _assemble
    monkeypatch.undo()
    freed = dict(seen)
    assert [n for n, _ in seen][:4] == ["rgb", "position", "normal", "uv"], seen
    assert all(freed["rgb"][k] for k in ("zbuf", "tri_id", "bary")), freed["rgb"]
    assert not freed["rgb"]["rgb"] and not freed["rgb"]["position"]  # (its own source: still needed)
    assert freed["position"]["rgb"] and not freed["position"]["position"]
    assert freed["normal"]["position"] and freed["uv"]["normal"]
    assert freed["ao"]["depth"]  # (depth comes before ao)
    want = render(scene, cams, batch_size=3, keep_gbuffer=True)
    for f in ("rgb", "mask", "depth", "position", "normal", "uv", "albedo", "ao", "coverage"):
        assert torch.equal(getattr(got, f), getattr(want, f)), f


def test_a_one_view_chunk_is_a_view_of_a_batched_chunk_bit_for_bit():
    """Eager, a chunk whose pixels are all one view's broadcasts that view's camera constants to its
    pixels instead of copying them (12 floats a pixel: the 10000x10000 grid's surface pass 42.7 ->
    34.2 MiB held); its images are exactly that view's in a chunk of several views."""
    scene = Scene(material=Material.preset("stones", size=32), grid=24)
    cams = Cameras.orbit(3, width=48, height=40)
    batched = render(scene, cams, batch_size=3)
    for v in range(3):
        one = render(scene, cams[v:v + 1], batch_size=1)
        for f in ("rgb", "mask", "depth", "position", "normal", "uv", "albedo", "ao"):
            assert torch.equal(getattr(one, f)[0], getattr(batched, f)[v]), (v, f)


@pytest.mark.parametrize("samples", [1, 4])
def test_the_gbuffer_is_the_drawn_pixels_scattered_into_each_buffer(samples):
    """``keep_gbuffer``: each buffer is its background (0, -1 for tri_id, False for mask) with the
    surface's drawn pixels written at their index, against a brute-force ``out[index] = value`` from
    the same surface; and chunked into the render's G-buffer (written into its slices) it is the
    one-chunk render's, bit for bit."""
    from texrelief.gbuffer import GBuffer, grid_surface
    from texrelief.grid import make_heightfield
    from texrelief.raster import rasterize_grid
    from texrelief.sampling import prepare
    mat = Material.preset("stones", size=32)
    cams = Cameras.orbit(3, width=40, height=32)
    hf = make_heightfield(12, prepare(mat.height), 0.1)
    s = grid_surface(hf, None, cams, rasterize_grid(hf, cams))
    gb = GBuffer.from_surface(s)
    n = 3 * 32 * 40
    for name, fill in (("mask", False), ("depth", 0), ("position", 0), ("uv", 0), ("normal", 0), ("tri_id", -1),
                       ("bary", 0)):
        src = torch.ones_like(s.index, dtype=torch.bool) if name == "mask" else getattr(s, name)
        want = torch.full((n,) + tuple(src.shape[1:]), fill, dtype=src.dtype)
        want[s.index] = src
        got = getattr(gb, name)
        assert got.shape[:3] == (3, 32, 40) and torch.equal(got.reshape(want.shape), want), name
    scene = Scene(material=mat, grid=12, samples=samples)
    one = render(scene, cams, batch_size=3, keep_gbuffer=True).gbuffer
    chunked = render(scene, cams, batch_size=1, keep_gbuffer=True).gbuffer
    for name in GBuffer.CHANNELS:
        assert torch.equal(getattr(one, name), getattr(chunked, name)), name
