"""Render speed: the default scene, parallax, shadows, the 1000x1000 grid, batching (issues 2 and 3).

Run ``pytest benchmarks/ --benchmark-only`` (see conftest.py for the environment
variables). Set-up (materials, cameras) is outside the timed part; each case is
warmed up once; views/s is in ``extra_info``. Ratios that a target is stated in
(POM vs no parallax, one batched call vs one call per view) are benchmarks of
their own in the same run, so compare their medians.
"""
import pytest

from conftest import COMPILE, DEVICE, run_views
from texrelief import Material, Parallax, Scene, Shadows, render
from texrelief.bench import standard_views


@pytest.fixture(scope="module")
def stones():
    return Material.preset("stones", device=DEVICE)


@pytest.fixture(scope="module")
def bricks():
    return Material.preset("bricks", device=DEVICE)


def orbit(n, size=256):
    return standard_views(n, size, DEVICE)


@pytest.mark.parametrize("compile_", COMPILE, ids=lambda c: "compiled" if c else "eager")
@pytest.mark.parametrize("views", [1, 8, 16, 32])
def test_default_scene(benchmark, threads, stones, views, compile_):
    """The default scene: 100x100 displaced grid, normal map, AO, Phong, 256x256."""
    benchmark.group = "default-256"
    scene = Scene(material=stones)
    cams = orbit(views)
    run_views(benchmark, lambda: render(scene, cams, compile=compile_), views, threads, compile=compile_)


@pytest.mark.parametrize("compile_", COMPILE, ids=lambda c: "compiled" if c else "eager")
def test_default_scene_image_only(benchmark, threads, stones, compile_):
    """The default scene, 16 views, returning the image alone (``outputs=()``: no label buffers
    written, as an OpenGL program that only draws)."""
    benchmark.group = "default-256"
    scene = Scene(material=stones)
    cams = orbit(16)
    run_views(benchmark, lambda: render(scene, cams, compile=compile_, outputs=()), 16, threads, compile=compile_,
              outputs="image")


@pytest.mark.parametrize("compile_", COMPILE, ids=lambda c: "compiled" if c else "eager")
@pytest.mark.parametrize("mode", ["none", "offset", "occlusion", "occlusion-adaptive", "relief"])
def test_parallax(benchmark, threads, bricks, mode, compile_):
    """Flat bricks, 16 views at 256x256: each parallax mode (32 layers) against none.

    ``occlusion-adaptive`` is Tatarchuk's POM: 32 layers at grazing angles down to 8 seen from
    above (``parallax.min_layers``), the count each pixel marches."""
    benchmark.group = "parallax-256"
    par = Parallax(mode="occlusion", layers=32, min_layers=8) if mode == "occlusion-adaptive" else \
        Parallax(mode=mode, layers=32)
    scene = Scene(material=bricks, displace=False, parallax=par)
    cams = orbit(16)
    run_views(benchmark, lambda: render(scene, cams, compile=compile_), 16, threads, mode=mode, compile=compile_)


@pytest.mark.parametrize("compile_", COMPILE, ids=lambda c: "compiled" if c else "eager")
@pytest.mark.parametrize("shadows", ["off", "soft", "hard"])
def test_shadows(benchmark, threads, bricks, shadows, compile_):
    """Flat bricks with 32-layer occlusion, 16 views at 256x256: the relief's shadows on itself
    (32 layers at grazing light, soft or hard) against none."""
    benchmark.group = "shadows-256"
    sh = Shadows(enabled=shadows != "off", softness=0.0 if shadows == "hard" else 1.0)
    scene = Scene(material=bricks, displace=False, parallax=Parallax(mode="occlusion", layers=32), shadows=sh)
    cams = orbit(16)
    run_views(benchmark, lambda: render(scene, cams, compile=compile_), 16, threads, shadows=shadows,
              compile=compile_)


@pytest.mark.parametrize("compile_", COMPILE, ids=lambda c: "compiled" if c else "eager")
def test_grid_1000(benchmark, threads, stones, compile_):
    """1000x1000 displaced grid (2M triangles), 4 views at 512x512."""
    benchmark.group = "grid-1000-512"
    scene = Scene(material=stones, grid=1000)
    cams = orbit(4, 512)
    run_views(benchmark, lambda: render(scene, cams, compile=compile_), 4, threads, rounds=3, compile=compile_)


@pytest.mark.parametrize("compile_", COMPILE, ids=lambda c: "compiled" if c else "eager")
def test_grid_1000_image_only(benchmark, threads, stones, compile_):
    """The 1000x1000 grid, 4 views at 512x512, returning the image alone (``outputs=()``)."""
    benchmark.group = "grid-1000-512"
    scene = Scene(material=stones, grid=1000)
    cams = orbit(4, 512)
    run_views(benchmark, lambda: render(scene, cams, compile=compile_, outputs=()), 4, threads, rounds=3,
              compile=compile_, outputs="image")


def _batching(benchmark, threads, stones, how, compile_):
    benchmark.group = "batching-32" + ("-compiled" if compile_ else "")
    scene = Scene(material=stones)
    cams = orbit(32)
    if how == "one-call":
        fn = lambda: render(scene, cams, compile=compile_)  # noqa: E731
    else:
        views = [cams[i] for i in range(32)]
        fn = lambda: [render(scene, c, compile=compile_) for c in views]  # noqa: E731
    run_views(benchmark, fn, 32, threads, rounds=3, how=how, compile=compile_)


@pytest.mark.parametrize("how", ["one-call", "per-view-calls"])
def test_batching_pays(benchmark, threads, stones, how):
    """32 views in one call against 32 calls of one view (compare the two medians), eager."""
    _batching(benchmark, threads, stones, how, False)


@pytest.mark.skipif(True not in COMPILE, reason="compiled variants: TEXRELIEF_BENCH_COMPILE=1")
@pytest.mark.parametrize("how", ["one-call", "per-view-calls"])
def test_batching_pays_compiled(benchmark, threads, stones, how):
    """The same, every call compiled (a separate test, so that the eager one keeps the ids of the
    saved baselines)."""
    _batching(benchmark, threads, stones, how, True)
