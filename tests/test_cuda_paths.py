"""texrelief's CUDA code paths on an emulated GPU (tests/fake_cuda.py), so that CI, which has no
GPU, runs them: every tensor of a render on the device (none left on the CPU, which CUDA would
refuse in the first operation mixing them), the results on it, and the same images as on the CPU
(the CUDA paths chunk and block differently: every view in one chunk, wider raster blocks).
A real GPU runs the suite with ``--device cuda`` (benchmarks/gpu_check.sh)."""
from __future__ import annotations

import contextlib
import dataclasses
import importlib

import pytest
import torch

from texrelief import Cameras, Material, Parallax, Scene, Shadows, TexreliefError, render

if torch.cuda.is_available():
    pytest.skip("a real GPU is here: the suite's --device cuda runs the CUDA paths on it", allow_module_level=True)
fake_cuda = pytest.importorskip("fake_cuda", reason="the emulated CUDA device needs torch's dispatch hooks")
from fake_cuda import FakeCuda, Mismatch, syncs  # noqa: E402

FIELDS = ("rgb", "mask", "depth", "position", "normal", "uv", "albedo", "ao")


def _cpu(t):
    return t.elem if isinstance(t, FakeCuda) else t


def test_the_emulated_device_refuses_what_cuda_refuses():
    """The emulation can fail: a CPU tensor of one element or more in an operation with a 'CUDA'
    one, a CPU value assigned into it, and ``.numpy()`` of it raise, as on a GPU; a 0-d CPU tensor
    (a scalar), CPU index tensors and copies are taken, as on a GPU."""
    with fake_cuda.fake_cuda():
        x = torch.arange(6.0, device="cuda")
        assert x.device.type == "cuda" and (x * 2).device.type == "cuda" and x.is_cuda
        for bad in (lambda: x + torch.ones(6), lambda: torch.where(x > 2, x, torch.zeros(6)),
                    lambda: x.__setitem__(slice(0, 2), torch.ones(2))):
            with pytest.raises(Mismatch):
                bad()
        with pytest.raises(TypeError, match="numpy"):
            x.numpy()
        assert (x + torch.tensor(1.0)).device.type == "cuda"  # a 0-d CPU tensor: a scalar
        assert x[torch.tensor([1, 3])].tolist() == [1.0, 3.0]  # CPU indices
        assert x.cpu().device.type == "cpu" and not isinstance(x.cpu(), FakeCuda)
        assert torch.zeros(2).to(x).device.type == "cuda" and torch.zeros(2).cuda().is_cuda
        assert x.sum().item() == 15.0 and syncs.get("_local_scalar_dense", 0) >= 1


def _same(got, want, what):
    for f in FIELDS:
        g, w = getattr(got, f), getattr(want, f)
        assert g.device.type == "cuda", (what, f)
        assert torch.equal(_cpu(g), w), (what, f, (_cpu(g).double() - w.double()).abs().max())


SCENES = {
    "default": lambda m: Scene(material=m, grid=16),
    "occlusion, shadows, 4 samples": lambda m: Scene(material=m, grid=16, samples=4, shadows=Shadows(enabled=True),
                                                   parallax=Parallax(mode="occlusion", layers=16, min_layers=4)),
    "relief, trilinear": lambda m: Scene(material=m, displace=False, filtering="trilinear",
                                         parallax=Parallax(mode="relief", layers=12)),
    "offset, anisotropic": lambda m: Scene(material=m, grid=8, filtering="anisotropic",
                                           parallax=Parallax(mode="offset")),
}


@pytest.mark.parametrize("case", list(SCENES))
def test_renders_on_the_emulated_gpu_are_the_cpu_renders(case):
    """Each scene rendered on 'CUDA' (its material and cameras there, and moved there by
    ``render(device=)``): every buffer and the G-buffer on the device, the same as on the CPU."""
    mat = Material.preset("stones", size=64)
    cams = Cameras.orbit(3, width=40, height=32)
    scene = SCENES[case](mat)
    want = render(scene, cams, keep_gbuffer=True)
    with fake_cuda.fake_cuda():
        gmat = Material.preset("stones", size=64, device="cuda")
        assert gmat.albedo.device.type == "cuda"
        got = render(SCENES[case](gmat), Cameras.orbit(3, width=40, height=32, device="cuda"), keep_gbuffer=True)
        moved = render(scene, cams, device="cuda")
    _same(got, want, case)
    _same(moved, want, case + " (device=)")
    tensors = {f.name: getattr(got.gbuffer, f.name) for f in dataclasses.fields(got.gbuffer)}
    tensors = {k: v for k, v in tensors.items() if isinstance(v, torch.Tensor)}
    assert len(tensors) >= 6 and all(v.device.type == "cuda" for v in tensors.values()), tensors.keys()
    for k, v in tensors.items():
        assert torch.equal(_cpu(v), getattr(want.gbuffer, k)), k


def test_per_view_lights_and_height_scales_and_a_batched_material_on_the_emulated_gpu():
    """The per-view arguments and a material of one map set a view, made on the CPU, on 'CUDA'."""
    from texrelief import Light
    bricks = Material.preset("bricks", size=32)
    mat = Material.from_tensors(albedo=torch.cat([bricks.albedo, bricks.albedo.flip(-1)]),
                                height=torch.cat([bricks.height, bricks.height.flip(-2)]))
    cams = Cameras.orbit(2, width=24, height=24)
    lights = [[Light(type="directional", direction=(0.3, -1.0, 0.2))],
              [Light(type="directional", direction=(-0.4, -1.0, 0.1))]]
    scene = Scene(material=mat, grid=8, parallax=Parallax(mode="occlusion", layers=8), shadows=Shadows(enabled=True))
    kw = {"view_lights": lights, "view_height_scales": [0.1, 0.25]}
    want = render(scene, cams, **kw)
    with fake_cuda.fake_cuda():
        got = render(scene, cams, device="cuda", **kw)
    _same(got, want, "per view")


def test_a_streamed_grid_on_the_emulated_gpu(monkeypatch):
    """A displaced grid past LAZY_VERTICES (its heights not stored, drawn in bands) on 'CUDA'."""
    scene = Scene(material=Material.preset("stones", size=32), grid=40)
    cams = Cameras.orbit(2, width=32, height=24)
    want = render(scene, cams)
    rm = importlib.import_module("texrelief.render")
    monkeypatch.setattr(rm, "LAZY_VERTICES", 100)  # (render's name decides, as in test_lazy_heights)
    assert rm.lazy_heights(scene)
    with fake_cuda.fake_cuda():
        got = render(scene, cams, device="cuda")
    for f in ("rgb", "mask", "depth"):
        assert getattr(got, f).device.type == "cuda"
        torch.testing.assert_close(_cpu(getattr(got, f)), getattr(want, f), rtol=0, atol=1e-5)


def test_mesh_rasterizer_and_memory_budget_on_the_emulated_gpu():
    """rasterize() of a mesh on 'CUDA', and render's budget from the device's free memory (a
    budget too small is refused naming it, before any work)."""
    from texrelief.raster import rasterize
    verts = torch.tensor([[-1.0, 0.0, -1.0], [1.0, 0.0, -1.0], [0.0, 0.3, 1.0], [1.0, 0.2, 1.0]])
    faces = torch.tensor([[0, 1, 2], [1, 3, 2]])
    cams = Cameras.orbit(2, width=20, height=16)
    want = rasterize(verts, faces, cams)
    with fake_cuda.fake_cuda():
        got = rasterize(verts.cuda(), faces.cuda(), Cameras.orbit(2, width=20, height=16, device="cuda"))
        assert int(want.mask.sum()) > 0
        for f in ("tri_id", "bary", "depth", "mask"):
            assert getattr(got, f).device.type == "cuda"
            assert torch.equal(_cpu(getattr(got, f)), getattr(want, f)), f
    scene = Scene(material=Material.preset("stones", size=32), grid=8)
    with fake_cuda.fake_cuda(free=1 << 20):  # 1 MiB free: refused
        with pytest.raises(TexreliefError, match="memory"):
            render(scene, Cameras.orbit(4, width=256, height=256), device="cuda")


def test_the_commands_on_the_emulated_gpu_write_the_cpu_files(tmp_path):
    """``texrelief render`` and ``texrelief generate`` with ``--device cuda`` (every result brought
    back to the host before it is written): byte for byte the files of the CPU commands."""
    pytest.importorskip("webdataset")
    from texrelief.cli import main
    runs = {"render": ["render", "--out", "{}/r"], "generate": ["generate", "--out", "{}/g", "--count", "6",
                                                               "--shard-size", "3", "--quiet"]}
    for where, extra, emulated in (("cpu", [], contextlib.nullcontext),
                                   ("gpu", ["--device", "cuda"], fake_cuda.fake_cuda)):
        for argv in runs.values():
            with emulated():
                assert main([a.format(tmp_path / where) for a in argv] + extra) == 0
    cpu_files = sorted(p.relative_to(tmp_path / "cpu") for p in (tmp_path / "cpu").rglob("*") if p.is_file())
    gpu_files = sorted(p.relative_to(tmp_path / "gpu") for p in (tmp_path / "gpu").rglob("*") if p.is_file())
    assert cpu_files == gpu_files and any(p.suffix == ".tar" for p in cpu_files) \
        and any(p.name == "contact_sheet.png" for p in cpu_files)
    for p in cpu_files:
        want, got = (tmp_path / "cpu" / p).read_bytes(), (tmp_path / "gpu" / p).read_bytes()
        if b'"device": "cuda"' in got:  # (generate's manifest records the device each shard was rendered on)
            assert b'"device": "cpu"' in want and b'"device": "cpu"' not in got, p
            got = got.replace(b'"device": "cuda"', b'"device": "cpu"')
        assert got == want, p


@pytest.mark.parametrize("pixels", [1 << 12, 1 << 20, 1 << 24])
def test_rare_classes_fold_at_the_cuda_thresholds(pixels):
    """On CUDA a dense class is rare below 1/32 of the z-buffer's pixels, between the CPU's
    threshold and raster.MIN_DENSE_CANDIDATES_CUDA (its budget past 4x: twice that): the folding
    of random class sizes around that threshold, on the device, against the rule spelled out."""
    from test_raster import _merge_rare_plainly

    from texrelief import raster
    least = min(raster.MIN_DENSE_CANDIDATES_CUDA, max(raster.MIN_DENSE_CANDIDATES, pixels // 32))
    assert (least > raster.MIN_DENSE_CANDIDATES) == (pixels > 32 * raster.MIN_DENSE_CANDIDATES)
    for seed in range(8):
        g = torch.Generator().manual_seed(seed)
        counts = [0] * (raster._DROPPED + 1)
        for c in torch.randperm(raster._LARGE, generator=g)[:20].tolist():  # about half of them rare
            counts[c] = 1 + int(torch.randint(0, 2 * least, (), generator=g)) // raster._CLASS_AREA[c]
        counts[raster._LARGE] = int(torch.randint(0, 3, (), generator=g)) * (seed % 2)
        counts[raster._CROSS] = seed % 3
        order = torch.randperm(sum(counts[:raster._DROPPED]), generator=g)
        want, want_new = _merge_rare_plainly(order, counts, least, 2 * least)
        with fake_cuda.fake_cuda():
            got, new = raster._merge_rare(order.cuda(), list(counts), pixels)
            assert got.device.type == "cuda"
            got = _cpu(got)
        assert got.tolist() == want and new == want_new
        if pixels == 1 << 24:  # (the case folds classes the CPU's threshold would draw alone)
            cpu_new = _merge_rare_plainly(order, counts)[1]
            assert sum(n > 0 for n in new) <= sum(n > 0 for n in cpu_new)


def test_a_cuda_call_launches_as_many_kernels_for_128_views_as_for_16():
    """On CUDA a render is one chunk up to 2**24 pixels, and its rasterizer's calls grow in size,
    not in number, with the views: 128 views of the default scene launch no more kernels than 16
    (each kernel is a few microseconds of launch on a GPU, which would bound its views per second;
    with 64-view chunks, B per-view copies and classes drawn apart, 128 views launched 3.9x the
    kernels of 16). The 128 views are the CPU's images bit for bit."""
    from texrelief.bench import standard_views
    scene = Scene(material=Material.preset("stones"))
    launched = {}
    for n in (16, 128):
        with fake_cuda.fake_cuda():
            cams = standard_views(n, 256, "cuda")
            render(Scene(material=Material.preset("stones", size=16)), cams)  # (first-call caches)
            fake_cuda.kernels.clear()
            got = render(scene, cams, device="cuda")
            launched[n] = sum(fake_cuda.kernels.values())
    assert launched[128] <= 1.1 * launched[16], launched
    want = render(scene, standard_views(128, 256))
    for f in ("rgb", "mask", "depth"):
        assert torch.equal(_cpu(getattr(got, f)), getattr(want, f)), f


@pytest.mark.parametrize("grid, views, size, distance", [
    (30, 16, 384, 2.5),  # large triangles: boxes drawn pixel by pixel, in the CUDA large-box chunks
    (100, 64, 128, 0.45),  # the eye inside the grid's extent: triangles crossing the near plane
    (200, 64, 128, 2.5),  # a fine grid (pre-tested quads)
])
def test_larger_cuda_calls_draw_the_cpu_images(grid, views, size, distance):
    """Calls large enough for the CUDA sizes to differ from the CPU's (classes folded up to 1/32
    of the chunk's pixels, pixel-by-pixel boxes in chunks of 1/8 of them, one chunk): every buffer
    bit for bit the CPU's."""
    scene = Scene(material=Material.preset("stones"), grid=grid)
    want = render(scene, Cameras.orbit(views, distance=distance, width=size, height=size))
    assert int(want.mask.sum()) > views * size * size // 10
    with fake_cuda.fake_cuda():
        got = render(scene, Cameras.orbit(views, distance=distance, width=size, height=size, device="cuda"),
                     device="cuda")
    for f in FIELDS:
        assert torch.equal(_cpu(getattr(got, f)), getattr(want, f)), f
