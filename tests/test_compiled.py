"""The opt-in ``torch.compile`` path gives the eager result (same pixels drawn, same values to rounding).

Compilation takes tens of seconds on a small CPU machine, so this is one test over the stages a
render compiles (rasterizer set-up, candidate tests, fine-grid cull, near-plane crossings,
G-buffer, parallax and shadow marches, Phong) with three scenes that between them reach every
compiled function and the int32 forms of the compiled CPU path.
"""
import torch

from texrelief import Cameras, Material, Parallax, Scene, Shadows, render


def test_compiled_render_matches_eager():
    cams = Cameras.orbit(3, elevation=35.0, distance=2.8, width=48, height=40)
    stones = Material.preset("stones", size=64)
    scenes = [Scene(material=stones, grid=12),  # coarse: boxes of several pixels
              Scene(material=stones, grid=90, normal="geometry",  # fine: the screen-space pre-test is on
                    parallax=Parallax(mode="occlusion", layers=8), shadows=Shadows(enabled=True))]
    # eyes a few hundredths above the surface: triangles cross the near plane (their own path)
    near = Cameras.look_at([(0.0, 0.02, 0.3), (0.5, 0.05, -0.2)], [(0.0, 0.0, -1.0), (-1.0, 0.0, 0.0)], fov_y=70,
                           width=48, height=40)
    # and 4 views in chunks of 2: compiled on the CPU their z-buffers are drawn ahead, in one call
    four = Cameras.orbit(4, elevation=50.0, distance=2.6, width=48, height=40)
    cases = [(s, cams, None) for s in scenes] + [(Scene(material=stones, grid=100), near, None),
                                                 (scenes[0], four, 2)]
    for scene, cams, bs in cases:
        eager = render(scene, cams, batch_size=bs)
        comp = render(scene, cams, compile=True, batch_size=bs)
        assert eager.mask.any() and (~eager.mask).any()
        assert torch.equal(comp.mask, eager.mask)
        for f in ("rgb", "depth", "position", "normal", "uv"):
            assert torch.allclose(getattr(comp, f), getattr(eager, f), atol=1e-4), f
    _assert_no_float_inputs_built_per_call()


# (the next two reuse the graphs the test above compiled: placed before the test that resets Dynamo)
def test_a_scene_s_numbers_change_the_compiled_render_as_the_eager_one_and_compile_nothing():
    """Every number of a scene (Phong constants, lights, height scale, shadow softness, background)
    changed after the first compiled render: the image is the eager one's, and nothing is compiled
    again. Python floats nested in an argument are constants of Dynamo's graph: the lights' list
    recompiled the shading for every new light (~2.5 s; a dataset whose samples each have their own
    light recompiled every sample), and the shininess was baked in with no guard at all (another
    one gave the first one's specular, up to 0.5 off)."""
    from dataclasses import replace

    from torch._dynamo.utils import counters

    from texrelief import Light, Phong
    cams = Cameras.orbit(3, elevation=35.0, distance=2.8, width=48, height=40)
    stones = Material.preset("stones", size=64)
    coarse = Scene(material=stones, grid=12)
    marched = Scene(material=stones, grid=90, normal="geometry", parallax=Parallax(mode="occlusion", layers=8),
                    shadows=Shadows(enabled=True))
    changes = [dict(phong=Phong(ka=0.1, kd=0.7, ks=0.4, shininess=32.0)), dict(phong=Phong(shininess=7.5)),
               dict(phong=Phong(shininess=0.0)), dict(phong=Phong(ka=0.35, ks=0.9, shininess=90.0)),
               dict(lights=(Light(position=(1.5, 2.5, 0.5), color=(1.0, 0.6, 0.4)),)),
               dict(lights=(Light(position=(-0.7, 1.2, 0.9), color=(0.5, 0.5, 1.0)),)),
               dict(height_scale=0.35), dict(height_scale=0.05), dict(background=(0.2, 0.4, 0.9))]
    for base, more in ((coarse, []), (marched, [dict(shadows=Shadows(enabled=True, softness=0.4)),
                                                dict(shadows=Shadows(enabled=True, softness=2.5))])):
        render(base, cams, compile=True)
        frames = counters["frames"]["ok"]
        for change in changes + more:
            scene = replace(base, **change)
            comp, eager = render(scene, cams, compile=True), render(scene, cams)
            assert torch.equal(comp.mask, eager.mask), change
            for f in ("rgb", "depth", "normal"):
                assert torch.allclose(getattr(comp, f), getattr(eager, f), atol=1e-4), (change, f)
        assert counters["frames"]["ok"] == frames, "compiled again for a new number"


def test_compiled_samples_are_the_eager_ones_and_generate_takes_compile(tmp_path):
    """render_samples / the datasets / generate with compile=True (`texrelief generate --compile`):
    the samples of the eager path, to rounding; each with its own light, none compiles again."""
    from torch._dynamo.utils import counters

    from texrelief.data import RenderDataset, render_samples, spec_from_dict
    from texrelief.generate import generate
    spec = spec_from_dict({"grid": 12, "image": {"width": 48, "height": 40}})
    eager = render_samples(spec, range(4))
    comp = render_samples(spec, range(2), compile=True)
    frames = counters["frames"]["ok"]
    comp += RenderDataset(spec, length=4, compile=True).__getitems__([2, 3])
    assert counters["frames"]["ok"] == frames  # new lights, cameras, materials: nothing compiled again
    assert len({tuple(s["light_position"].tolist()) for s in eager}) == 4
    for e, c in zip(eager, comp):
        assert c["key"] == e["key"] and torch.equal(c["mask"], e["mask"])
        for f in ("rgb", "depth", "normal", "uv"):
            assert torch.allclose(c[f], e[f], atol=1e-4), f
    r = generate(spec, tmp_path / "ds", count=3, shard_size=2, progress=False, log=lambda m: None, compile=True)
    assert r["rendered"] == 3 and r["manifest"] is not None


def test_compiled_marches_take_each_view_s_height_scale():
    """render(..., view_height_scales=...) compiled, with parallax and shadows (each ray's scale,
    tolerance and 1 / scale go to the compiled samples as tensors, subset with the working set):
    the eager render's pixels and values to rounding, and new scales compile nothing again (after
    two renders: the first may meet a working set of one ray, a size Dynamo specialises on)."""
    from torch._dynamo.utils import counters

    from texrelief import Light
    cams = Cameras.orbit(3, elevation=35.0, distance=2.8, width=48, height=40)
    marched = Scene(material=Material.preset("stones", size=64), grid=12, parallax=Parallax(mode="occlusion", layers=8),
                    shadows=Shadows(enabled=True, softness=0.0), lights=(Light(position=(2.0, 0.5, 0.8)),))
    frames = None
    for n, scales in enumerate(([0.1, 0.3, 0.0], [0.25, 0.05, 0.4], [0.15, 0.2, 0.33], [0.0, 0.12, 0.21])):
        comp = render(marched, cams, compile=True, view_height_scales=scales)
        eager = render(marched, cams, view_height_scales=scales)
        assert torch.equal(comp.mask, eager.mask)
        for f in ("rgb", "normal", "uv"):
            assert torch.allclose(getattr(comp, f), getattr(eager, f), atol=1e-4), f
        assert not torch.equal(eager.uv[0], eager.uv[1])
        if n >= 2:
            assert counters["frames"]["ok"] == frames, "compiled again for new height scales"
        frames = counters["frames"]["ok"]


def _assert_no_float_inputs_built_per_call():
    """Dynamo makes each Python float a compiled function reads from a global, a default argument
    or an argument a tensor input, built again at every call (``torch._as_tensor_fullprec`` in the
    code it runs before the graph): ~25 us per float and call. The functions called many times a
    render (the rasterizer's blocks, the parallax layers) read none; only shading and the G-buffer,
    called once a chunk, take floats (material constants and pixel offsets)."""
    from torch._dynamo.eval_frame import _debug_get_cache_entry_list

    from texrelief._compile import _compiled
    once_a_chunk = {"shade_pixels", "phong", "_surface"}
    seen = 0
    for fn in _compiled:
        entries = _debug_get_cache_entry_list(fn.__code__)
        seen += len(entries)
        if fn.__name__ in once_a_chunk:
            continue
        for e in entries:
            assert "_as_tensor_fullprec" not in e.code.co_names, fn.__qualname__
    assert seen >= 10  # (the three scenes reach every compiled function)


def test_compiled_floordiv_is_exact():
    """raster.floordiv, compiled (float64 quotient, truncated), equals integer floor division on the
    values where rounding could push a quotient up: just below and at multiples of the divisor,
    and random ones up to 2**40."""
    from texrelief.raster import floordiv
    fn = torch.compile(lambda a, d: floordiv(a, d), dynamic=True)
    g = torch.Generator().manual_seed(0)
    for d in (1, 3, 7, 100, 256, 20201, 65536, (1 << 26) + 1):
        k = torch.randint(0, (1 << 52) // d - 2, (2000,), generator=g)
        a = torch.cat([k * d - 1, k * d, k * d + d - 1, torch.randint(0, 1 << 40, (2000,), generator=g)]).clamp(min=0)
        assert torch.equal(fn(a, d), a // d), d


def test_compiled_fine_grid_zbuffer_is_the_generic_paths():
    """Compiled, the fine-grid cull tests lines of centres too (raster._PRETEST_LINE): the z-buffer
    is still exactly the generic per-triangle path's."""
    from texrelief._compile import compiling
    from texrelief.grid import Heightfield, lattice_clip, triangle_corners
    from texrelief.raster import new_zbuffer, rasterize_clip, rasterize_grid
    n, w, h = 200, 64, 48
    g = torch.Generator().manual_seed(5)
    hf = Heightfield(n, torch.rand(1, n + 1, n + 1, generator=g) * 0.25)
    cams = Cameras.look_at([(0.2, 1.3, 1.9), (-1.3, 1.2, 1.4), (0.1, 0.4, 2.2)], (0, 0, 0), fov_y=60, width=w,
                           height=h)
    clip = lattice_clip(hf, cams.full_matrix().to(hf.y.dtype), 0, n)
    ci, cj = triangle_corners(n, torch.arange(2 * n * n))
    ref = new_zbuffer(len(cams), h, w)
    rasterize_clip(clip[:, ci, cj], h, w, ref)
    from texrelief import raster
    counted, setup = [], raster._setup_sorted

    def counting(src, order, *args):  # the triangles that reach the set-up
        counted.append(order.shape[0])
        return setup(src, order, *args)
    raster._setup_sorted = counting
    try:
        eager = rasterize_grid(hf, cams)
        n_eager, counted[:] = sum(counted), []
        with compiling(True):
            got = rasterize_grid(hf, cams)
        n_compiled = sum(counted)
    finally:
        raster._setup_sorted = setup
    assert torch.equal(eager, ref) and torch.equal(got, ref)
    assert (ref != torch.iinfo(torch.int64).max).sum() > 2000
    assert n_compiled < 0.9 * n_eager  # the lines of centres were culled


def test_compiled_functions_keep_more_variants_than_dynamos_default():
    """A compiled function gets a variant per thread count, integer dtype, None-or-tensor argument
    and 0/1 size Dynamo specialises on; past Dynamo's default limit of 8 it would run the new ones
    eagerly for the rest of the process. Ten ranks of uv_to_grid's input all run compiled
    (each call's graph is counted by Dynamo) and give the eager values."""
    import pytest
    from torch._dynamo.utils import counters

    from texrelief._compile import RECOMPILE_LIMIT, compiling
    from texrelief.sampling import uv_to_grid
    assert RECOMPILE_LIMIT > 8
    torch._dynamo.reset()  # (no variant compiled by an earlier test)
    g = torch.Generator().manual_seed(1)
    before = counters["stats"]["unique_graphs"]
    with compiling(True):
        for rank in range(1, 11):
            uv = torch.rand((2,) * (rank - 1) + (3, 2), generator=g) * 3 - 1
            assert torch.allclose(uv_to_grid(uv, 8, 5), uv_to_grid.eager(uv, 8, 5), atol=1e-6), rank
    compiled = counters["stats"]["unique_graphs"] - before
    if compiled == 0:
        pytest.skip("this torch does not count compiled graphs")
    assert compiled == 10


def test_older_torch_gets_the_limit_raised_inside_compiling(monkeypatch):
    """Where torch.compile takes no recompile_limit (torch < 2.13), compiling() raises Dynamo's
    global limit to RECOMPILE_LIMIT for its block only, and leaves it alone when not compiling."""
    import torch._dynamo

    from texrelief import _compile
    monkeypatch.setattr(_compile, "_LIMIT_KW", False)
    before = torch._dynamo.config.cache_size_limit
    with _compile.compiling(True):
        assert torch._dynamo.config.cache_size_limit >= _compile.RECOMPILE_LIMIT > before
    assert torch._dynamo.config.cache_size_limit == before
    with _compile.compiling(False):
        assert torch._dynamo.config.cache_size_limit == before


def test_compiled_float64_render_matches_eager():
    """dtype=float64 compiled takes the same int32 paths on the CPU (the z-buffer keys are built
    from the float32 bits of the depth either way) and draws what eager draws."""
    scene = Scene(material=Material.preset("stones", size=32), grid=12)
    cams = Cameras.orbit(2, elevation=35.0, distance=2.8, width=24, height=20)
    eager = render(scene, cams, dtype=torch.float64)
    comp = render(scene, cams, dtype=torch.float64, compile=True)
    assert comp.rgb.dtype == torch.float64 and eager.mask.any()
    assert torch.equal(comp.mask, eager.mask)
    for f in ("rgb", "depth", "normal", "uv"):
        assert torch.allclose(getattr(comp, f), getattr(eager, f), atol=1e-9), f


_TINY_FIRST = r"""
import glob, os, sys
import torch
import torch._inductor.config as inductor_config
from texrelief import raster
from texrelief._compile import compiling

torch.set_num_threads(int(sys.argv[1]))
x = torch.linspace(-0.5, 0.5, 8)  # 8 vertices: Inductor's size hint alone would keep the loops serial
on = torch.get_num_threads() > 1 and os.environ.get("TEXRELIEF_DYNAMIC_THREADS") != "0"
with compiling():
    assert inductor_config.cpp.dynamic_threads == on
    got = raster._vertex_records(x, x.flip(0), torch.full_like(x, 2.0), 16, 16)
assert not inductor_config.cpp.dynamic_threads  # restored after the block
assert torch.equal(got, raster._vertex_records.eager(x, x.flip(0), torch.full_like(x, 2.0), 16, 16))
# (the kernels' sources: they include Inductor's prefix header, or, torch 2.3, define `kernel`)
kernels = [p for p in glob.glob(os.path.join(os.environ["TORCHINDUCTOR_CACHE_DIR"], "**", "*.cpp"), recursive=True)
           if any(m in open(p).read() for m in ("cpp_prefix.h", "void kernel("))]
assert kernels, "no kernel source written"
print(sum("#pragma omp parallel" in open(p).read() for p in kernels), len(kernels))
"""


def test_compiled_loops_run_on_every_thread_whatever_size_they_were_first_compiled_for(tmp_path):
    """Inductor builds a CPU loop serial when the example it first compiles a function for is small,
    keeps that code for every later size (``dynamic=True``) and hands it to later processes from its
    on-disk cache, which is keyed by the graph, not the size. A first compiled render of a small scene
    then left the 32-view default scene's triangle set-up on one thread for good (0.76 against 0.45 ms
    per view on two). Inside ``compiling()`` on several threads every generated loop is a parallel
    region (Inductor's ``cpp.dynamic_threads``); on one thread, or with ``TEXRELIEF_DYNAMIC_THREADS=0``,
    the code is left as Inductor builds it."""
    import os
    import subprocess
    import sys
    for threads, flag in ((2, "1"), (1, "1"), (2, "0")):
        env = dict(os.environ, TORCHINDUCTOR_CACHE_DIR=str(tmp_path / f"inductor{threads}-{flag}"),
                   TEXRELIEF_DYNAMIC_THREADS=flag)
        env.pop("TORCHINDUCTOR_CPP_DYNAMIC_THREADS", None)  # (Inductor's own default for it: off)
        out = subprocess.run([sys.executable, "-c", _TINY_FIRST, str(threads)], env=env, capture_output=True,
                             text=True, timeout=600)
        assert out.returncode == 0, out.stderr[-3000:]
        parallel, kernels = map(int, out.stdout.split()[-2:])
        assert parallel == (kernels if threads > 1 and flag == "1" else 0), (threads, flag, parallel, kernels)
