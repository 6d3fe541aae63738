"""texrelief against peer renderers on the default scene (OpenGL via moderngl; PyTorch3D if present).

The default scene: the stones preset, 100x100 displaced grid, normal map, AO, Phong,
16 orbit views at 256x256. The OpenGL peer is ``gl_reference.GLRenderer``, an
independent OpenGL 3.3 implementation of SCENE.md, on a headless EGL context (Mesa
llvmpipe on a machine without a GPU). Both run on one thread: llvmpipe's
``LP_NUM_THREADS`` (set here before the first context is made; override with
``TEXRELIEF_BENCH_GL_THREADS``) and ``torch.set_num_threads``. The GL timing includes
reading every buffer back into numpy (as texrelief returns them all) and ``ctx.finish()``;
the ``draw-only`` case leaves the readback out. ms/view is ``extra_info['ms_per_view']`` (wall, from
the median) and ``extra_info['cpu_ms_per_view']`` (process CPU time, every thread of the process).

Running the module also writes ``benchmarks/peers.png``: view 0, texrelief | OpenGL |
8 x |difference|. Skipped without moderngl / EGL.
"""
import os

GL_THREADS = int(os.environ.get("TEXRELIEF_BENCH_GL_THREADS", "1"))
os.environ["LP_NUM_THREADS"] = str(GL_THREADS)  # llvmpipe reads it when its first screen is made

import time  # noqa: E402

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402

from conftest import DEVICE, run_views  # noqa: E402
from texrelief import Material, Scene, render  # noqa: E402
from texrelief.bench import standard_views  # noqa: E402

VIEWS, SIZE = 16, 256
PNG = os.path.join(os.path.dirname(os.path.abspath(__file__)), "peers.png")


def orbit(n=VIEWS, size=SIZE):
    return standard_views(n, size, DEVICE)


@pytest.fixture(scope="module")
def stones():
    return Material.preset("stones", device=DEVICE)


@pytest.fixture
def one_thread():
    old = torch.get_num_threads()
    torch.set_num_threads(GL_THREADS)
    yield GL_THREADS
    torch.set_num_threads(old)


@pytest.fixture(scope="module")
def gl(stones):
    pytest.importorskip("moderngl", exc_type=ImportError)
    import gl_reference as G
    try:
        r = G.GLRenderer(SIZE, SIZE)
    except Exception as e:
        pytest.skip(f"no headless OpenGL 3.3 context: {type(e).__name__}: {e}")
    maps, settings, views = G.from_texrelief(Scene(material=stones.to("cpu")), orbit().to("cpu"))
    r.set_scene(maps, settings)
    r.views = views
    yield r
    r.release()


def cpu_timed(fn, log):
    """``fn`` that appends its process CPU time (all threads of this process) to ``log``: wall
    time is unreliable on a shared machine, CPU time is what each renderer costs."""
    def call():
        c0 = time.process_time()
        out = fn()
        log.append(time.process_time() - c0)
        return out
    return call


def record_cpu(benchmark, log):
    benchmark.extra_info["cpu_ms_per_view"] = 1000 * float(np.median(log[1:] if len(log) > 1 else log)) / VIEWS


def gl_extra(r):
    return {"renderer": "opengl", "gl_renderer": r.ctx.info["GL_RENDERER"], "gl_version": r.ctx.info["GL_VERSION"],
            "lp_num_threads": os.environ.get("LP_NUM_THREADS"), "depth_bits": r.depth_bits, "size": SIZE}


@pytest.mark.parametrize("compile_", [False, True] if os.environ.get("TEXRELIEF_BENCH_COMPILE") == "1" else [False],
                         ids=lambda c: "compiled" if c else "eager")
@pytest.mark.parametrize("buffers", ["all-buffers", "image-only"])
def test_texrelief_default_scene(benchmark, one_thread, stones, compile_, buffers):
    """texrelief.render of the default scene, 16 views at 256x256, one thread (eager, and compiled
    with ``TEXRELIEF_BENCH_COMPILE=1``): every buffer, or the image alone (``outputs=()``, as
    OpenGL's ``draw-only``)."""
    benchmark.group = "peers-default-256"
    scene, cams = Scene(material=stones), orbit()
    outputs = () if buffers == "image-only" else None
    log = []
    run_views(benchmark, cpu_timed(lambda: render(scene, cams, compile=compile_, outputs=outputs), log), VIEWS,
              one_thread, rounds=3, renderer="texrelief", size=SIZE, compile=compile_, buffers=buffers)
    record_cpu(benchmark, log)


@pytest.mark.parametrize("readback", ["all-buffers", "draw-only"])
def test_opengl_default_scene(benchmark, one_thread, gl, readback):
    """The OpenGL peer on the same scene and views (maps and grid uploaded outside the timing)."""
    benchmark.group = "peers-default-256"
    log = []
    fn = cpu_timed(lambda: gl.draw_views(gl.views, read=readback == "all-buffers"), log)
    run_views(benchmark, fn, VIEWS, one_thread, rounds=3, readback=readback, **gl_extra(gl))
    record_cpu(benchmark, log)


def test_pytorch3d_default_scene(benchmark, one_thread, stones):
    """PyTorch3D MeshRasterizer + HardPhongShader on the displaced stones grid (albedo texture, vertex
    normals; no normal map / AO, which PyTorch3D's shaders lack). Skipped without PyTorch3D."""
    pytest.importorskip("pytorch3d")
    from pytorch3d.renderer import (FoVPerspectiveCameras, HardPhongShader, MeshRasterizer, MeshRenderer,
                                    PointLights, RasterizationSettings, TexturesUV, look_at_view_transform)
    from pytorch3d.structures import Meshes
    import gl_reference as G
    benchmark.group = "peers-default-256"
    cams = orbit()
    xz, tris = G.grid_mesh(100)
    h = stones.height[0, 0].cpu().double().numpy()
    u, v = (xz[:, 0] + 1) / 2, (1 - xz[:, 1]) / 2
    y = 0.2 * G.sample_bilinear_repeat(h, u, v)
    verts = torch.tensor(np.c_[xz[:, 0], y, xz[:, 1]], dtype=torch.float32, device=DEVICE)
    faces = torch.tensor(tris, dtype=torch.int64, device=DEVICE)
    uvs = torch.tensor(np.c_[u, v], dtype=torch.float32, device=DEVICE)
    tex = TexturesUV(maps=stones.albedo[0].permute(1, 2, 0)[None].expand(VIEWS, -1, -1, -1),
                     faces_uvs=faces[None].expand(VIEWS, -1, -1), verts_uvs=uvs[None].expand(VIEWS, -1, -1))
    meshes = Meshes(verts=verts[None].expand(VIEWS, -1, -1), faces=faces[None].expand(VIEWS, -1, -1), textures=tex)
    R, Tr = look_at_view_transform(eye=cams.eye, at=cams.target, up=cams.up, device=DEVICE)
    p3cams = FoVPerspectiveCameras(R=R, T=Tr, fov=45.0, znear=0.01, zfar=100.0, device=DEVICE)
    lights = PointLights(location=[[0.0, 2.0, 0.0]], ambient_color=[[0.2] * 3], diffuse_color=[[0.8] * 3],
                         specular_color=[[0.6] * 3], device=DEVICE)
    renderer = MeshRenderer(MeshRasterizer(p3cams, RasterizationSettings(image_size=SIZE, faces_per_pixel=1)),
                            HardPhongShader(device=DEVICE, cameras=p3cams, lights=lights))
    run_views(benchmark, lambda: renderer(meshes), VIEWS, one_thread, rounds=3, renderer="pytorch3d", size=SIZE)


def test_write_peers_png(gl, stones):
    """benchmarks/peers.png: view 0, texrelief | OpenGL | 8 x |difference| (and the agreement numbers)."""
    import imageio.v3 as iio
    import gl_reference as G
    cams = orbit(1).to("cpu")
    ours = G.texrelief_buffers(render(Scene(material=stones.to("cpu")), cams))
    theirs = gl.render(None, None, gl.views[:1])
    a, b = ours["rgb"][0], theirs["rgb"][0]
    diff = np.clip(8 * np.abs(a - b), 0, 1)
    row = np.concatenate([a, np.ones((SIZE, 4, 3)), b, np.ones((SIZE, 4, 3)), diff], 1)
    iio.imwrite(PNG, np.floor(np.clip(row, 0, 1) * 255 + 0.5).astype(np.uint8))
    both = ours["mask"][0] & theirs["mask"][0]
    print(f"\nwrote {PNG}: mask agreement {100 * (ours['mask'][0] == theirs['mask'][0]).mean():.3f}%, "
          f"rgb PSNR {G.psnr(a[both], b[both]):.2f} dB over {int(both.sum())} pixels")
    assert (ours["mask"][0] == theirs["mask"][0]).mean() >= 0.995
