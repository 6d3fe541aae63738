"""The rasterizer against brute-force truth: coverage, watertightness, perspective, depth order."""
import math

import pytest
import torch

from texrelief import Cameras, rasterize
from texrelief.grid import Heightfield, triangle_corners
from texrelief.raster import resolve
from texrelief.raster import rasterize_grid as _zbuffer_grid


def rasterize_grid(hf, cams, **kw):
    return resolve(_zbuffer_grid(hf, cams, **kw), len(cams), cams.height, cams.width)


def _pixel_rays(cams, i=0):
    """World-space ray directions (H, W, 3) through pixel centres, float64, from the camera basis."""
    s, u, b = [t[i].double() for t in cams.basis()]
    h, w = cams.height, cams.width
    th = math.tan(math.radians(float(cams.fov_y[i])) / 2)
    x = (2 * (torch.arange(w, dtype=torch.float64) + 0.5) / w - 1) * th * w / h
    y = (1 - 2 * (torch.arange(h, dtype=torch.float64) + 0.5) / h) * th
    return x[None, :, None] * s + y[:, None, None] * u - b


def _ray_triangle(o, d, a, b, c):
    """Moller-Trumbore, float64: (hit mask, t, barycentrics) for rays d (..., 3) from o."""
    e1, e2 = b - a, c - a
    p = torch.linalg.cross(d, e2.expand_as(d), dim=-1)
    det = (p * e1).sum(-1)
    inv = 1 / det
    tv = o - a
    bu = (tv * p).sum(-1) * inv
    q = torch.linalg.cross(tv.expand_as(d), e1.expand_as(d), dim=-1)
    bv = (d * q).sum(-1) * inv
    t = (e2 * q).sum(-1) * inv
    hit = (bu >= 0) & (bv >= 0) & (bu + bv <= 1) & (t > 0)
    return hit, t, torch.stack([1 - bu - bv, bu, bv], -1)


def test_single_triangle_covers_exactly_the_centres_inside(device):
    cams = Cameras.look_at((0.3, 2.0, 1.7), (0, 0, 0), fov_y=50, width=61, height=47, dtype=torch.float64,
                           device=device)
    tri = torch.tensor([[-0.9, 0.1, -0.7], [0.8, -0.2, -0.4], [0.1, 0.3, 0.95]], dtype=torch.float64, device=device)
    frags = rasterize(tri, torch.tensor([[0, 1, 2]], device=device), cams)
    d = _pixel_rays(cams.to("cpu"))
    hit, t, bary = _ray_triangle(cams.eye[0].cpu(), d, *tri.cpu())
    assert hit.sum() > 200  # the test is not vacuous
    assert torch.equal(frags.mask[0].cpu(), hit)
    # barycentrics are perspective-correct: those of the 3D hit point (float64: 1e-9)
    assert torch.allclose(frags.bary[0].cpu()[hit], bary[hit], atol=1e-9)
    # depth is along the view axis: t * (d . forward), forward = -b
    fwd = -cams.basis()[2][0].cpu()
    assert torch.allclose(frags.depth[0].cpu()[hit], (t * (d * fwd).sum(-1))[hit], rtol=1e-9)


def test_grid_is_watertight_no_pixel_twice(device):
    """Every pixel whose ray meets the square is covered exactly once by the grid's triangles."""
    n = 9
    cams = Cameras.look_at((0.4, 2.2, 1.9), (0.05, 0, 0.0), fov_y=55, width=97, height=81, dtype=torch.float64,
                           device=device)
    hf = Heightfield(n, torch.zeros(1, n + 1, n + 1, dtype=torch.float64, device=device))
    # count coverage by rasterizing each triangle alone: a pixel on a shared edge must go to one side only
    tid = torch.arange(2 * n * n, device=device)
    ci, cj = triangle_corners(n, tid)
    verts = torch.stack([hf.xz(cj), torch.zeros_like(hf.xz(cj)), hf.xz(ci)], -1).reshape(-1, 3)
    faces = torch.arange(verts.shape[0], device=device).view(-1, 3)
    count = torch.zeros(cams.height, cams.width, dtype=torch.long, device=device)
    for f in range(faces.shape[0]):
        count += rasterize(verts, faces[f:f + 1], cams).mask[0].long()
    # truth: pixels whose ray meets the plane y = 0 inside the square
    d = _pixel_rays(cams.to("cpu"))
    o = cams.eye[0].cpu()
    t = -o[1] / d[..., 1]
    p = o + t[..., None] * d
    inside = (p[..., 0].abs() < 1) & (p[..., 2].abs() < 1) & (t > 0)
    on_border = ((p[..., 0].abs() - 1).abs() < 1e-9) | ((p[..., 2].abs() - 1).abs() < 1e-9)
    assert inside.sum() > 2000
    assert (count.cpu()[inside] == 1).all(), "holes or double coverage inside the grid"
    assert (count.cpu()[~inside & ~on_border] == 0).all()
    # and the whole-grid z-buffer path draws the same pixels
    tri_id, mask = rasterize_grid(hf, cams)
    assert torch.equal(mask[0].cpu(), count.cpu() > 0)


def test_edges_exactly_on_pixel_centres_drawn_once(device):
    """Top-down view where grid lines pass exactly through pixel centres (the tie rule)."""
    n = 4
    # 2 atan(1/3): the square fills the image; 9 px across puts lattice lines on pixel centres
    fov = math.degrees(2 * math.atan(1 / 3))
    cams = Cameras.look_at((0, 3, 0), (0, 0, 0), (0, 0, -1), fov, 8 * n + 1, 8 * n + 1, dtype=torch.float64,
                           device=device)
    tid = torch.arange(2 * n * n, device=device)
    hf = Heightfield(n, torch.zeros(1, n + 1, n + 1, dtype=torch.float64, device=device))
    ci, cj = triangle_corners(n, tid)
    verts = torch.stack([hf.xz(cj), torch.zeros_like(hf.xz(cj)), hf.xz(ci)], -1).reshape(-1, 3)
    faces = torch.arange(verts.shape[0], device=device).view(-1, 3)
    count = sum(rasterize(verts, faces[f:f + 1], cams).mask[0].long() for f in range(faces.shape[0]))
    inner = count[1:-1, 1:-1]
    assert (inner == 1).all()


def test_perspective_correct_uv_matches_inverse_projection(device):
    """uv of the flat grid equals the analytic ray/plane intersection mapped to uv."""
    n = 6
    cams = Cameras.look_at((-0.7, 0.9, 2.1), (0.1, 0, -0.2), fov_y=60, width=64, height=48, dtype=torch.float64,
                           device=device)
    from texrelief.gbuffer import GBuffer, grid_surface
    hf = Heightfield(n, torch.zeros(1, n + 1, n + 1, dtype=torch.float64, device=device))
    gb = GBuffer.from_surface(grid_surface(hf, None, cams, _zbuffer_grid(hf, cams)))
    mask = gb.mask
    d = _pixel_rays(cams.to("cpu"))
    o = cams.eye[0].cpu()
    t = -o[1] / d[..., 1]
    p = o + t[..., None] * d
    uv = torch.stack([(p[..., 0] + 1) / 2, (1 - p[..., 2]) / 2], -1)
    m = mask[0].cpu()
    assert m.sum() > 400
    assert torch.allclose(gb.uv[0].cpu()[m], uv[m], atol=1e-9)
    assert torch.allclose(gb.position[0].cpu()[m], p[m], atol=1e-9)


def test_nearer_surface_wins_whatever_the_order(device):
    cams = Cameras.look_at((0, 0, 3), (0, 0, 0), fov_y=40, width=32, height=32, dtype=torch.float64, device=device)
    near = torch.tensor([[-1, -1, 0.5], [1, -1, 0.5], [0, 1, 0.5]], dtype=torch.float64)
    far = torch.tensor([[-2, -2, -0.5], [2, -2, -0.5], [0, 2, -0.5]], dtype=torch.float64)
    for order in ([near, far], [far, near]):
        v = torch.cat(order).to(device)
        frags = rasterize(v, torch.tensor([[0, 1, 2], [3, 4, 5]], device=device), cams)
        near_id = 0 if order[0] is near else 1
        d_near = 3 - 0.5
        both = frags.mask[0]
        centre = frags.tri_id[0, 16, 16].item()
        assert centre == near_id
        drawn_near = frags.tri_id[0] == near_id
        assert torch.allclose(frags.depth[0][drawn_near], torch.full_like(frags.depth[0][drawn_near], d_near))
        assert both.sum() > drawn_near.sum()  # the far one shows around the near one


def test_triangle_crossing_the_near_plane(device):
    """A camera just above a big triangle that reaches behind it: only the visible part, no garbage."""
    cams = Cameras.look_at((0, 0.05, 0), (0, 0.0, -1), fov_y=90, width=40, height=30, dtype=torch.float64,
                           device=device)
    tri = torch.tensor([[-5, 0, 3], [5, 0, 3], [0, 0, -5]], dtype=torch.float64, device=device)  # under the eye
    frags = rasterize(tri, torch.tensor([[0, 1, 2]], device=device), cams)
    d = _pixel_rays(cams.to("cpu"))
    hit, t, bary = _ray_triangle(cams.eye[0].cpu(), d, *tri.cpu())
    depth = t * (d * (-cams.basis()[2][0].cpu())).sum(-1)
    hit &= (depth >= 0.01) & (depth <= 100)
    assert hit.sum() > 100 and (~hit).sum() > 100
    assert torch.equal(frags.mask[0].cpu(), hit)
    assert torch.isfinite(frags.depth).all() and torch.isfinite(frags.bary).all()
    assert torch.allclose(frags.bary[0].cpu()[hit], bary[hit], atol=1e-8)


def test_grazing_view_of_large_grid_bounded_memory(device):
    """A 300x300 grid at a grazing angle: long thin triangles; rendering still agrees with coverage truth."""
    n = 300
    cams = Cameras.look_at((0, 0.08, 2.5), (0, 0, 0), fov_y=30, width=128, height=64, dtype=torch.float64,
                           device=device)
    hf = Heightfield(n, torch.zeros(1, n + 1, n + 1, dtype=torch.float64, device=device))
    tri_id, mask = rasterize_grid(hf, cams, triangles_per_block=20000)
    d = _pixel_rays(cams.to("cpu"))
    o = cams.eye[0].cpu()
    t = -o[1] / d[..., 1]
    p = o + t[..., None] * d
    inside = (p[..., 0].abs() < 1) & (p[..., 2].abs() < 1) & (t > 0)
    agree = (mask[0].cpu() == inside).double().mean()
    assert inside.sum() > 300
    assert agree == 1.0


def test_batch_of_views_equals_views_one_by_one(device):
    cams = Cameras.orbit(5, elevation=35, distance=2.7, width=40, height=30, dtype=torch.float64, device=device)
    g = torch.Generator().manual_seed(1)
    n = 7
    y = (torch.rand(1, n + 1, n + 1, generator=g, dtype=torch.float64) * 0.3).to(device)
    hf = Heightfield(n, y)
    tid, mask = rasterize_grid(hf, cams)
    for i in range(len(cams)):
        t1, m1 = rasterize_grid(hf, cams[i])
        assert torch.equal(t1[0], tid[i]) and torch.equal(m1[0], mask[i])


@pytest.mark.parametrize("chunk", [7, 1000, 1 << 20])
def test_candidate_chunking_does_not_change_the_result(chunk, device):
    from texrelief.raster import new_zbuffer, rasterize_clip, resolve
    g = torch.Generator().manual_seed(2)
    tri = (torch.rand(1, 40, 3, 3, generator=g) * 2 - 1).to(device)
    tri[..., 2] = tri[..., 2].abs() + 0.5  # w > 0
    z1 = new_zbuffer(1, 40, 50, device)
    rasterize_clip(tri, 40, 50, z1, candidate_chunk=chunk)
    z2 = new_zbuffer(1, 40, 50, device)
    rasterize_clip(tri, 40, 50, z2)
    assert torch.equal(z1, z2)
    assert (resolve(z1, 1, 40, 50)[1]).any()


def test_float32_fine_grid_has_no_holes():
    """A 1500x1500 grid at 160x160 (sub-pixel slivers): float32 draws exactly the pixels float64 draws."""
    from texrelief import Material, Scene, render
    g = torch.Generator().manual_seed(3)
    h = torch.nn.functional.interpolate(torch.rand(1, 1, 8, 8, generator=g), size=(64, 64), mode="bicubic").clamp(0, 1)
    mat = Material.from_tensors(height=h)
    cams = Cameras.look_at((0.4, 1.1, 1.9), (0, 0, 0), fov_y=45, width=160, height=160)
    scene = Scene(material=mat, grid=1500, height_scale=0.1)
    m32 = render(scene, cams).mask[0]
    m64 = render(scene, cams, dtype=torch.float64).mask[0]
    inner, nb = m32[1:-1, 1:-1], m32[:-2, 1:-1] & m32[2:, 1:-1] & m32[1:-1, :-2] & m32[1:-1, 2:]
    assert int((~inner & nb).sum()) == 0  # no isolated holes
    assert (m32 == m64).float().mean() > 0.999


@pytest.mark.parametrize("n,size,eye", [(12, (40, 30), (0.4, 1.6, 2.2)),  # coarse: dense blocks, large boxes
                                        (160, (64, 48), (0.2, 1.3, 1.9)),  # fine: cull + screen-space pre-test
                                        (30, (48, 40), (0.1, 0.05, 0.6)),  # eye near the surface: near-plane crossings
                                        (8, (64, 48), (0.1, 0.05, 0.6))])  # the same, coarse
def test_grid_path_equals_the_generic_triangle_path(n, size, eye, device):
    """rasterize_grid (lattice cull, pre-test, per-class blocks) writes exactly the z-buffer of the
    generic per-triangle path fed the same clip-space corners."""
    from texrelief.grid import lattice_clip
    from texrelief.raster import new_zbuffer, rasterize_clip, rasterize_grid as zgrid
    w, h = size
    g = torch.Generator().manual_seed(n)
    hf = Heightfield(n, (torch.rand(1, n + 1, n + 1, generator=g) * 0.25).to(device))
    eyes = [eye, (-1.3, 1.2, 1.4), (1.9, 0.9, -0.8), (0.0, 2.6, 0.3)]
    cams = Cameras.look_at(eyes, (0, 0, 0), fov_y=60, width=w, height=h, device=device)
    clip = lattice_clip(hf, cams.full_matrix().to(hf.y.dtype), 0, n)  # (B, n+1, n+1, 3)
    ci, cj = triangle_corners(n, torch.arange(2 * n * n, device=device))
    tri = clip[:, ci, cj]  # (B, T, 3, 3)
    ref = new_zbuffer(len(cams), h, w, device)
    rasterize_clip(tri, h, w, ref)
    for tpb in (None, 997):
        got = zgrid(hf, cams, triangles_per_block=tpb)
        assert torch.equal(got, ref)
    assert (ref != torch.iinfo(torch.int64).max).sum() > 1000


@pytest.mark.parametrize("line", [1, 2, 3])
def test_line_pretest_drops_only_triangles_that_miss_every_centre_of_their_box(line):
    """raster._outside_line_box (the fine-grid cull) against a float64 point-in-triangle test of every
    centre of a one-row or one-column box: it never drops a triangle holding one of them, and it
    drops most of the others (the cull is conservative, not vacuous)."""
    from texrelief.raster import _FX, _FY, _outside_line_box
    g = torch.Generator().manual_seed(line)
    n = 20000
    # small random triangles in pixel units around the origin
    corners = torch.rand(3, 2, n, generator=g, dtype=torch.float64) * torch.rand(1, 1, n, generator=g,
                                                                              dtype=torch.float64) * 3.5 - 0.7
    recs = []
    for k in range(3):
        r = torch.zeros(9, n, dtype=torch.float32)
        r[_FX], r[_FY] = corners[k, 0].float(), corners[k, 1].float()
        recs.append(r)
    fx, fy = corners[:, 0], corners[:, 1]
    c0, c1 = torch.ceil(fx.amin(0) - 1e-3), torch.floor(fx.amax(0) + 1e-3)
    r0, r1 = torch.ceil(fy.amin(0) - 1e-3), torch.floor(fy.amax(0) + 1e-3)
    nc, nr = (c1 - c0 + 1).clamp(0, 17), (r1 - r0 + 1).clamp(0, 17)
    miss = _outside_line_box(*recs, c0.float(), r0.float(), nc.float(), nr.float(), line)

    def inside(px, py):  # float64, either orientation, edges included
        e = [(fx[(i + 1) % 3] - fx[i]) * (py - fy[i]) - (fy[(i + 1) % 3] - fy[i]) * (px - fx[i]) for i in range(3)]
        return ((e[0] >= 0) & (e[1] >= 0) & (e[2] >= 0)) | ((e[0] <= 0) & (e[1] <= 0) & (e[2] <= 0))

    is_line = (torch.minimum(nc, nr) == 1) & (torch.maximum(nc, nr) <= line)
    holds = torch.zeros(n, dtype=torch.bool)
    along = nc > 1
    for k in range(17):
        cx, cy = c0 + k * along, r0 + k * ~along
        holds |= (k < torch.maximum(nc, nr)) & inside(cx, cy)
    assert not (miss & holds).any()  # conservative
    assert not (miss & ~is_line).any()  # only boxes of one row or column, up to `line` centres
    candidates = is_line & ~holds
    assert candidates.sum() > 1000 and (miss & candidates).sum() > 0.9 * candidates.sum()


def test_dense_keys_32_bit_form_gives_the_int64_form_keys(monkeypatch):
    """raster._dense_keys on float boxes and int32 ids (the form compiled CPU renders use, see
    raster._draw_classes) gives exactly the pixels and keys of the int64 form, for triangle ids up
    to 2**31 - 1 and candidates outside, behind or past the far plane (EMPTY)."""
    from texrelief import raster as R
    calls, dense = [], R._dense_keys

    def spy(*args):
        calls.append(args)
        return dense(*args)
    monkeypatch.setattr(R, "_dense_keys", spy)
    g = torch.Generator().manual_seed(3)
    b, t, h, w = 2, 3000, 40, 56
    centre = torch.rand(b, t, 1, 2, generator=g) * 2.4 - 1.2
    xy = centre + torch.randn(b, t, 3, 2, generator=g) * torch.rand(b, t, 1, 1, generator=g) * 0.15
    wc = torch.rand(b, t, 1, 1, generator=g) * 60 + 0.05  # some past the far plane, some near the near plane
    tri = torch.cat([xy * wc, wc.expand(b, t, 3, 1)], -1)
    zbuf = R.new_zbuffer(b, h, w)
    R.rasterize_clip(tri, h, w, zbuf, id_offset=2 ** 31 - t)
    assert calls
    ids_seen, empty, drawn = 0, 0, 0
    for rec, box, ids, *rest in calls:
        assert box.dtype == ids.dtype == torch.int64  # eager: the int64 form
        pix, key = dense.eager(rec, box, ids, *rest)[:2]
        pix32, key32 = dense.eager(rec, box.to(rec.dtype), ids.to(torch.int32), *rest)[:2]
        assert torch.equal(pix32, pix) and torch.equal(key32, key)
        ids_seen = max(ids_seen, int(ids[R._TID].max()))
        empty += int((key == R.EMPTY).sum())
        drawn += int((key != R.EMPTY).sum())
    assert ids_seen > 2 ** 31 - 100 and empty > 1000 and drawn > 1000


def test_keys_both_forms_build_the_documented_key():
    """raster._keys, in both of its forms (int64 ids: eager, and compiled where ids are int64, as
    on CUDA; int32 ids, as compiled on the CPU), gives the key ``(float32 bits of depth) * 2**32 +
    id`` computed here in Python integers, and EMPTY where not inside or the depth is outside
    [near, far] (NaN, negative, past the far plane), for (K,) ids broadcast over (bh, bw, K)
    candidates as the dense blocks call it."""
    import struct

    from texrelief import raster as R
    g = torch.Generator().manual_seed(5)
    bh, bw, k = 6, 10, 66
    depth = torch.rand(bh * bw * k, generator=g) * 120 - 10  # below near, in range, past far
    depth[::97] = float("nan")
    depth[1::89] = 0.01  # the near and far planes themselves are in range
    depth[2::83] = 100.0
    depth = depth.view(bh, bw, k)
    inside = torch.rand(bh, bw, k, generator=g) > 0.3
    tid64 = torch.randint(0, 2 ** 32, (k,), generator=g)  # int64 ids use the whole low half
    tid64[:8] = torch.tensor([0, 1, 2 ** 31 - 1, 2 ** 31, 2 ** 32 - 2, 2 ** 32 - 1, 7, 2 ** 30])

    def f32(x):
        return struct.unpack("<f", struct.pack("<f", x))[0]
    near, far = f32(0.01), f32(100.0)  # (a float32 tensor is compared with the constants in float32)

    def expected(tid):
        out = []
        ids = tid.expand(bh, bw, k).reshape(-1).tolist()
        for d, i, t in zip(depth.reshape(-1).tolist(), inside.reshape(-1).tolist(), ids):
            bits = struct.unpack("<i", struct.pack("<f", d))[0]
            ok = i and near <= d <= far
            out.append(bits * 2 ** 32 + (t & 0xFFFFFFFF) if ok else R.EMPTY)
        return torch.tensor(out, dtype=torch.int64).view(bh, bw, k)

    want64 = expected(tid64)
    assert (want64 == R.EMPTY).sum() > 1000 and (want64 != R.EMPTY).sum() > 1000
    assert torch.equal(R._keys(depth, tid64, inside), want64)
    tid32 = tid64 % 2 ** 31
    assert torch.equal(R._keys(depth, tid32.to(torch.int32), inside), expected(tid32))


def test_vertex_major_set_up_gives_the_planar_set_up_records(monkeypatch):
    """raster._setup_sorted on the vertex-major copy of a block's records (the form compiled CPU
    renders of coarse grids use, see raster.rasterize_grid) gives exactly the records and corner
    indices of the planar form, for every block of a grid seen from several sides (some corners
    behind the near plane)."""
    from texrelief import raster as R
    from texrelief.grid import lattice_block
    calls, setup = [], R._setup_sorted

    def spy(*args):
        calls.append(args)
        return setup(*args)
    monkeypatch.setattr(R, "_setup_sorted", spy)
    n, h, w = 40, 96, 128  # (2 n^2 < h w / 2: no pre-test)
    g = torch.Generator().manual_seed(8)
    hf = Heightfield(n, torch.rand(1, n + 1, n + 1, generator=g) * 0.2)
    cams = Cameras.look_at([(0.3, 1.6, 1.8), (-1.9, 0.9, 0.2), (0.0, 0.05, 0.4)], (0, 0, 0), fov_y=70, width=w,
                           height=h)
    R.rasterize_grid(hf, cams, triangles_per_block=2000)  # several blocks and pieces
    assert len(calls) > 3
    mats = cams.full_matrix().to(hf.y.dtype)
    set_up = 0
    for src, order, q, nn, nrows, r0, hh, ww, vm in calls:
        assert q is None and vm is False  # eager, coarse grid: the planar form
        vrec, vmaj = R._lattice_records.eager(*lattice_block(hf, mats, r0, r0 + nrows), h, w, True)
        assert torch.equal(vrec.view(R._VREC, -1), src)
        planar = setup.eager(src, order, q, nn, nrows, r0, hh, ww)
        vertex_major = setup.eager(vmaj.view(-1, R._VERTEX_MAJOR_ROWS), order, q, nn, nrows, r0, hh, ww, True)
        for a, b in zip(vertex_major, planar):
            assert torch.equal(a, b)
        set_up += order.numel()
    assert set_up > 4000


def test_near_and_far_literals_of_the_compiled_functions_are_near_and_far():
    """The rasterizer's compiled functions hold NEAR and FAR as literals (a float global costs
    every compiled call a tensor built from it): they compare exactly as the constants do, at
    them and one ulp (of float32 and float64) either side."""
    from texrelief.cameras import FAR, NEAR
    from texrelief.raster import _behind, _clamped_to_near, _depth_in_range, _front
    for dt in (torch.float32, torch.float64):
        def around(v):
            t = torch.tensor(v, dtype=dt)
            return torch.stack([torch.nextafter(t, t - 1), t, torch.nextafter(t, t + 1), t * float("nan")])
        w = around(NEAR)
        assert torch.equal(_front(w), w >= NEAR) and torch.equal(_behind(w), w < NEAR)
        torch.testing.assert_close(_clamped_to_near(w), w.clamp(min=NEAR), rtol=0, atol=0, equal_nan=True)
        d = torch.cat([around(NEAR), around(FAR)])
        assert torch.equal(_depth_in_range(d), (d >= NEAR) & (d <= FAR))
        assert _front(w).tolist() == [False, True, True, False]


def test_eager_constants_compute_what_the_python_numbers_compute():
    """_compile.constant, eager: a cached 0-d tensor of the dtype, an ordinary tensor even when
    first asked for in inference mode, with which every kind of operation the hot paths make
    gives, bit for bit, what the Python number gives (the number rounded to the dtype either
    way): on values around it, signed zeros, infinities and NaN, float32 and float64."""
    from texrelief._compile import constant
    ops = [torch.add, torch.sub, torch.mul, torch.div, lambda x, c: c - x, torch.ge, torch.le, torch.lt, torch.gt]
    g = torch.Generator().manual_seed(11)
    with torch.inference_mode():
        first = constant(0.123456789, torch.float32)
    assert not first.is_inference() and constant(0.123456789, torch.float32) is first
    for dt in (torch.float32, torch.float64):
        for v in (0.5, 1, 0.01, 100.0, 2.0 / 7, 2.0 / 256, 0.5 + 0.3, 1e-3, -0.25, -0.0, 0.0):
            c = constant(v, dt)
            assert c.dim() == 0 and c.dtype == dt and c.device.type == "cpu" and constant(v, dt) is c
            t = torch.tensor([v], dtype=dt)
            x = torch.cat([torch.randn(2000, generator=g, dtype=dt) * 300, t, torch.nextafter(t, t - 1),
                           torch.nextafter(t, t + 1), torch.tensor([0.0, -0.0, float("inf"), -float("inf"),
                                                                     float("nan")], dtype=dt)])
            for op in ops:
                got, want = op(x, c), op(x, v)
                assert got.dtype == want.dtype, (dt, v, op)
                torch.testing.assert_close(got, want, rtol=0, atol=0, equal_nan=True)
                if got.is_floating_point():  # (signed zeros too)
                    assert torch.equal(torch.signbit(got), torch.signbit(want)), (dt, v, op)
    x = torch.ones(3)
    assert constant(x, torch.float32) is x and constant(True, torch.float32) is True
    assert constant(0.5, torch.int64) == 0.5 and isinstance(constant(0.5, torch.int64), float)  # (would promote)
    assert torch.signbit(constant(-0.0, torch.float32)) and not torch.signbit(constant(0.0, torch.float32))


def test_eager_dense_calls_convert_no_python_number_and_build_no_offsets(monkeypatch):
    """An eager dense call of the rasterizer, once its block shape has been seen, makes no
    ``arange`` and converts no Python float (each a 0-d ``_to_copy``, ~2 us of a ~500 us call):
    its block offsets come from a cache and its float constants are 0-d tensors. Its pixels and
    keys are those of offsets built afresh, and a whole render leaves the cached offsets as they
    were made (nothing writes into them)."""
    from torch.profiler import profile

    from texrelief import Material, Scene, render
    from texrelief import raster as R
    from texrelief.render import _Prepared
    calls, dense = [], R._dense_keys

    def spy(*args):
        calls.append(args)
        return dense(*args)
    monkeypatch.setattr(R, "_dense_keys", spy)
    scene = Scene(material=Material.preset("stones"))  # (enough triangles for several block shapes)
    cams = Cameras.orbit(2, elevation=35.0, distance=2.5, width=256, height=256)
    prep = _Prepared(scene, torch.device("cpu"), torch.float32)
    R.rasterize_grid(prep.hf, cams)
    monkeypatch.setattr(R, "_dense_keys", dense)
    assert len({(a[3], a[4]) for a in calls}) >= 3  # several block shapes
    with torch.inference_mode():
        for args in calls:
            dense(*args)  # (the shape seen once)
            with profile(record_shapes=True) as prof:
                pix, key = dense(*args)[:2]
            names = [e.name for e in prof.events()]
            assert "aten::arange" not in names, args[3:5]
            scalar_copies = [e for e in prof.events() if e.name == "aten::_to_copy" and e.input_shapes
                             and e.input_shapes[0] == []]
            assert not scalar_copies, args[3:5]
            monkeypatch.setattr(R, "_BLOCK_OFFSETS", {})  # (built afresh: the same pixels and keys)
            pix2, key2 = dense(*args)[:2]
            assert torch.equal(pix, pix2) and torch.equal(key, key2)
    monkeypatch.setattr(R, "_BLOCK_OFFSETS", {})
    render(scene, cams)
    assert len(R._BLOCK_OFFSETS) >= 3
    for args, cached in R._BLOCK_OFFSETS.items():
        assert not any(t.is_inference() for t in cached)
        for a, b in zip(cached, R._block_offsets(*args)):
            torch.testing.assert_close(a, b, rtol=0, atol=0, equal_nan=True)


def test_eager_vertex_records_written_row_by_row_are_the_stacked_ones(monkeypatch):
    """raster._vertex_records, eager (each row written into the record as it is computed), gives
    the record of its compiled form (all rows stacked at once, run eagerly here) bit for bit, for
    vertices in front, on and behind the near plane, outside the image, and NaN; and
    grid.lattice_clip_planar (its sum in place) gives ``cx + cz + y row`` bit for bit."""
    from texrelief import raster as R
    from texrelief.grid import lattice_clip_planar
    g = torch.Generator().manual_seed(17)
    for dt in (torch.float32, torch.float64):
        x = torch.randn(3, 7, 41, generator=g, dtype=dt) * 3
        y = torch.randn(3, 7, 41, generator=g, dtype=dt) * 3
        ww = torch.rand(3, 7, 41, generator=g, dtype=dt) * 4 - 1
        ww[0, 0, :4] = torch.tensor([0.01, 0.0, -0.0, float("nan")], dtype=dt)
        x[1, 1, :2] = float("nan")
        with monkeypatch.context() as m:
            m.setattr(R, "ROW_BY_ROW_RECORDS_FROM", 0)  # (these few vertices written row by row too)
            got = R._vertex_records.eager(x, y, ww, 37, 53)
        with monkeypatch.context() as m:
            m.setattr(torch.compiler, "is_compiling", lambda: True)
            want = R._vertex_records.eager(x, y, ww, 37, 53)
        assert torch.equal(R._vertex_records.eager(x, y, ww, 37, 53).nan_to_num(), want.nan_to_num())
        assert got.shape == want.shape == (R._VREC, 3, 7, 41)
        torch.testing.assert_close(got, want, rtol=0, atol=0, equal_nan=True)
        xs, zs = torch.randn(41, generator=g, dtype=dt), torch.randn(8, generator=g, dtype=dt)
        heights, rows = torch.randn(2, 8, 41, generator=g, dtype=dt), torch.randn(2, 3, 4, generator=g, dtype=dt)
        cx = rows[:, :, 0, None, None] * xs[None, None, None, :]
        cz = rows[:, :, 2, None, None] * zs[None, None, :, None] + rows[:, :, 3, None, None]
        assert torch.equal(lattice_clip_planar(xs, zs, heights, rows), cx + cz + rows[:, :, 1, None, None] * heights[:, None])


def test_eager_set_up_records_are_the_compiled_forms(monkeypatch):
    """raster._setup, eager (rows written into the records, the sign applied to the rounded rows in
    one pass, the box record row by row), gives the records of its compiled form (rows stacked,
    run eagerly here) bit for bit: triangles of both orientations, crossing and behind the near
    plane, degenerate, past the image and NaN; int64 and int32 ids."""
    from texrelief import raster as R
    g = torch.Generator().manual_seed(5)
    for dt, ids in ((torch.float32, torch.int64), (torch.float32, torch.int32), (torch.float64, torch.int64)):
        t, h, w = 600, 37, 53
        x, y = (torch.randn(3, t, generator=g, dtype=dt) * 2 for _ in range(2))
        ww = torch.rand(3, t, generator=g, dtype=dt) * 3 - 0.5
        x[:, :40] = x[0, :40]  # degenerate: three equal corners
        y[:, :40] = y[0, :40]
        ww[:, :40] = ww[0, :40]
        x[1, 40:45] = float("nan")
        recs = [R._vertex_records.eager(x[k], y[k], ww[k], h, w)[:R._SETUP_ROWS] for k in range(3)]
        view = torch.randint(0, 4, (t,), generator=g).to(ids)
        tid = torch.randperm(t, generator=g).to(ids)
        got = R._setup.eager(*recs, view, tid, h, w)
        with monkeypatch.context() as m:
            m.setattr(torch.compiler, "is_compiling", lambda: True)
            want = R._setup.eager(*recs, view, tid, h, w)
        assert torch.equal(got[1], want[1]) and got[1].dtype == ids
        a, b = got[0], want[0]
        assert a.shape == b.shape == (R._TREC, t) and a.dtype == b.dtype == dt
        nan = a.isnan()
        assert torch.equal(nan, b.isnan()) and not nan[:, 45:].any()
        bits = torch.int32 if dt == torch.float32 else torch.int64
        assert torch.equal(a.masked_fill(nan, 0).view(bits), b.masked_fill(nan, 0).view(bits))  # (-0.0 too)
        assert (a[R._THR.stop - 1, :40] == float("inf")).all()  # degenerate: covers nothing


def test_eager_floordiv_is_integer_floor_division():
    """raster.floordiv, eager (a shift for a power of two), equals ``//`` for int32 and int64,
    powers of two and not, values up to 2**40."""
    from texrelief.raster import floordiv
    g = torch.Generator().manual_seed(3)
    for dt, top in ((torch.int64, 2 ** 40), (torch.int32, 2 ** 31 - 1)):
        a = torch.cat([torch.randint(0, top, (500,), generator=g), torch.arange(300)]).to(dt)
        for d in (1, 2, 3, 64, 100, 256, 255, 257, 65536, 2 ** 20):
            got = floordiv(a, d)
            assert got.dtype == dt and torch.equal(got, a // d), (dt, d)


def test_sorted_corners_decode_the_flat_triangle_index():
    """raster._sorted_corners of triangles indexed in a block's (B, 2, R, n) order gives the
    lattice indices of the corners (v00, v01, v10) for half 0, (v01, v11, v10) for half 1 in the
    (B, R+1, n+1) lattice, the view and the recorded id 2 (i n + j) + half of the whole grid."""
    from texrelief import raster as R
    b, nrows, n, r0 = 3, 4, 7, 5
    order = torch.randperm(b * 2 * nrows * n)[:50]
    (c0, c1, c2), view, tid = R._sorted_corners(order, None, n, nrows, r0)
    for k, o in enumerate(order.tolist()):
        v, half, i, j = o // (2 * nrows * n), o // (nrows * n) % 2, o // n % nrows, o % n
        steps = (((0, 0), (0, 1), (1, 0)), ((0, 1), (1, 1), (1, 0)))[half]  # (row, column) of each corner
        at = [(v * (nrows + 1) + i + di) * (n + 1) + j + dj for di, dj in steps]
        assert [int(c0[k]), int(c1[k]), int(c2[k])] == at
        assert int(view[k]) == v and int(tid[k]) == 2 * ((r0 + i) * n + j) + half


def test_compiled_form_of_the_surface_pass_gathers_the_views_constants_as_the_eager_copy(monkeypatch):
    """gbuffer.grid_surface in its compiled form (the views' (12, B) table of constants goes into
    the pass and is gathered there, not copied to every pixel first; int32 indices), run eagerly,
    gives the eager surface bit for bit: 3 views, uv derivatives, the vertex normals."""
    from texrelief import Material, Scene, _compile
    from texrelief import gbuffer as G
    from texrelief.bench import standard_views
    from texrelief.render import _Prepared
    prep = _Prepared(Scene(material=Material.preset("stones"), grid=20), torch.device("cpu"), torch.float32)
    cams = standard_views(3, 32)
    z = _zbuffer_grid(prep.hf, cams)
    want = G.grid_surface(prep.hf, prep.vnormals, cams, z, derivatives=True)
    seen, eager = [], G._surface.eager
    with monkeypatch.context() as m:
        m.setattr(_compile, "enabled", lambda: True)
        m.setattr(G, "_surface", lambda *a, **k: seen.append(a[4].shape) or eager(*a, **k))
        got = G.grid_surface(prep.hf, prep.vnormals, cams, z, derivatives=True)
    assert seen == [(12, 3)] and len(set(want.counts)) > 1 and want.counts == got.counts
    for f in ("index", "view", "tri_id", "depth", "position", "uv", "normal", "bary", "duv_dx", "duv_dy"):
        assert torch.equal(getattr(got, f), getattr(want, f)), f


def test_rasterize_refuses_bad_meshes_naming_the_argument():
    from texrelief import TexreliefError
    cams = Cameras.look_at((0, 3, 0), up=(0, 0, -1), width=8, height=6)
    v = torch.tensor([[-1., 0, -1], [1, 0, -1], [0, 0, 1]])
    f = torch.tensor([[0, 1, 2]])
    cases = [
        (v.half(), f, cams, r"verts must be float32 or float64, got torch.float16"),
        (v.long(), f, cams, r"verts must be float32 or float64, got torch.int64"),
        (v[:, :2], f, cams, r"verts must be a \(V, 3\) or \(B, V, 3\) tensor, got \(3, 2\)"),
        (v.expand(3, -1, -1), f, Cameras.orbit(2, width=8, height=6), r"verts has a batch of 3 but cameras has 2"),
        (v, torch.tensor([0, 1, 2]), cams, r"faces must be an \(F, 3\) tensor, got \(3,\)"),
        (v, f.float(), cams, r"faces must be integer vertex indices, got torch.float32"),
        (v, torch.tensor([[0, 1, 3]]), cams, r"faces holds vertex index 3, outside \[0, 3\)"),
        (v, torch.tensor([[0, -1, 2]]), cams, r"faces holds vertex index -1, outside \[0, 3\)"),
        (v, f, "camera", r"cameras must be a Cameras, got str"),
    ]
    for verts, faces, c, msg in cases:
        with pytest.raises(TexreliefError, match=r"rasterize\(\): " + msg):
            rasterize(verts, faces, c)


def test_rasterize_of_no_faces_is_empty_and_int32_faces_are_indices():
    cams = Cameras.orbit(2, width=8, height=6)
    v = torch.tensor([[-1., 0, -1], [1, 0, -1], [0, 0, 1]], dtype=torch.float64)
    empty = rasterize(v, torch.zeros(0, 3, dtype=torch.int64), cams)
    assert empty.tri_id.shape == (2, 6, 8) and bool((empty.tri_id == -1).all()) and not bool(empty.mask.any())
    assert empty.bary.shape == (2, 6, 8, 3) and empty.bary.dtype == torch.float64 and not bool(empty.bary.any())
    a = rasterize(v, torch.tensor([[0, 1, 2]]), cams)
    b = rasterize(v, torch.tensor([[0, 1, 2]], dtype=torch.int32), cams)
    assert bool(a.mask.any()) and torch.equal(a.tri_id, b.tri_id) and torch.equal(a.bary, b.bary)


@pytest.mark.parametrize("n", [0, 1, 4095, 4096, 20000, 32767, 32768, 50000])
def test_class_order_is_the_stable_argsort(n):
    """The rasterizer's class sort pads lists of 2^12 to 2^15 keys up to 2^15 (torch's CPU sort is
    a comparison sort below that, ~7x slower at 20,000 keys): the order must be exactly
    ``torch.argsort(cls, stable=True)``'s, ties in their original order, every class up to 66 and
    the padding's 255 left out -- checked against the plain sort and by brute force."""
    from texrelief.raster import _DROPPED, _class_order
    g = torch.Generator().manual_seed(n)
    cls = torch.randint(0, _DROPPED + 1, (n,), generator=g).to(torch.uint8)
    got = _class_order(cls)
    assert torch.equal(got, torch.argsort(cls, stable=True))
    # brute force: the sorted keys are non-decreasing and equal keys keep increasing positions
    key = cls.to(torch.int64)[got] * (n + 1) + got
    assert got.shape == (n,) and (key[1:] > key[:-1]).all()
    assert torch.equal(torch.sort(got).values, torch.arange(n))


@pytest.mark.parametrize("grad_mode", ["grad", "no_grad", "inference_mode"])
def test_z_buffers_are_ordinary_tensors_and_barycentrics_keep_their_gradient(grad_mode):
    """Both rasterizers draw their z-buffer under ``torch.inference_mode`` (no gradient reaches an
    integer buffer), whatever mode the caller is in: what they return must still be ordinary
    tensors (writable in place outside inference mode, savable for backward), the same in every
    mode, and the generic path's barycentrics keep their gradient to the vertices (checked
    against finite differences)."""
    import contextlib
    ctx = {"grad": contextlib.nullcontext, "no_grad": torch.no_grad, "inference_mode": torch.inference_mode}[grad_mode]
    cams = Cameras.look_at((0.3, 2.0, 1.7), (0, 0, 0), fov_y=50, width=13, height=11, dtype=torch.float64)
    hf = Heightfield(6, (0.1 * torch.rand(1, 7, 7, dtype=torch.float64)).requires_grad_())
    tri = torch.tensor([[-0.9, 0.1, -0.7], [0.8, -0.2, -0.4], [0.1, 0.3, 0.95]], dtype=torch.float64)
    faces = torch.tensor([[0, 1, 2]])
    with ctx():
        z = _zbuffer_grid(hf, cams)
        frags = rasterize(tri, faces, cams)
    want_z = _zbuffer_grid(hf.__class__(6, hf.y.detach()), cams)
    if grad_mode != "inference_mode":  # (tensors made in inference mode are inference tensors: the caller's choice)
        assert not z.is_inference() and not frags.tri_id.is_inference() and not frags.bary.is_inference()
        z.add_(0)  # in place, outside inference mode
    assert torch.equal(z, want_z) and bool((z != z.max()).any())  # something drawn, the same in every mode
    v = tri.clone().requires_grad_()
    w = torch.tensor([1.0, -2.0, 0.5], dtype=torch.float64)
    covered = rasterize(v, faces, cams).mask
    assert int(covered.sum()) > 10
    assert torch.autograd.gradcheck(lambda v: (rasterize(v, faces, cams).bary * w).sum(-1)[covered], (v,))


def test_rare_classes_take_a_roomier_block_only_to_spare_the_pixel_by_pixel_call():
    """A rare class with no block within 4x of its own (1 row x 4 columns) goes to a roomier
    populated block (4 rows x 6 columns, 6x) while the candidates so added fit
    raster.ROOMY_FOLD_CANDIDATES and no box is drawn pixel by pixel. With such a box, or past the
    budget, it is left with the other rare class (12 rows x 1 column), whose shared 12 x 4 block is
    12x its own, so it is drawn pixel by pixel, as before the budget."""
    from texrelief.raster import _DROPPED, _LARGE, _LEVELS, ROOMY_FOLD_CANDIDATES, _merge_rare
    top = len(_LEVELS)
    lv = {v: i for i, v in enumerate(_LEVELS)}

    def cls(rows, cols):
        return lv[cols] * top + lv[rows]
    thin, tall, host, shared = cls(1, 4), cls(12, 1), cls(4, 6), cls(12, 4)

    def folded(n_thin, n_large):
        counts = [0] * (_DROPPED + 1)
        counts[thin], counts[tall], counts[host], counts[_LARGE] = n_thin, 59, 1000, n_large  # (host: 24,000)
        order = torch.arange(sum(counts[:_DROPPED]))
        got, new = _merge_rare(order, list(counts), PIXELS)
        want, want_new = _merge_rare_plainly(order, counts)
        assert got.tolist() == want and new == want_new
        return new
    new = folded(158, 0)
    assert new[host] == 1158 and new[tall] == 59 and new[_LARGE] == 0
    new = folded(158, 3)  # a box drawn pixel by pixel anyway: no roomier block
    assert new[_LARGE] == 161 and new[shared] == 59 and new[host] == 1000
    over = ROOMY_FOLD_CANDIDATES // 24 + 1  # past the budget in the 4 x 6 block (but still rare)
    assert over * 4 < 8192
    new = folded(over, 0)
    assert new[_LARGE] == over and new[shared] == 59 and new[host] == 1000


#: a z-buffer's pixels for the CPU's folding tests (its thresholds do not depend on them)
PIXELS = 4 * 256 * 256


def _merge_rare_plainly(order, counts, least=None, roomy_budget=None):
    """:func:`texrelief.raster._merge_rare`'s rule spelled out, class by class (the reference), with
    the CPU's thresholds (or ``least`` candidates and a budget of ``roomy_budget``)."""
    from texrelief.raster import _CLASS_AREA, _CROSS, _LARGE, _LEVELS, MIN_DENSE_CANDIDATES, ROOMY_FOLD_CANDIDATES
    least = MIN_DENSE_CANDIDATES if least is None else least
    roomy_budget = ROOMY_FOLD_CANDIDATES if roomy_budget is None else roomy_budget
    top = len(_LEVELS)

    def contains(t, c):  # t's blocks contain c's boxes
        return t // top >= c // top and t % top >= c % top

    def holds(t, c):  # ... at most 4x the candidates
        return contains(t, c) and _CLASS_AREA[t] <= 4 * _CLASS_AREA[c]
    dense = [c for c in range(_LARGE) if counts[c]]
    rare = [c for c in dense if counts[c] * _CLASS_AREA[c] < least]
    hosts = [c for c in dense if c not in rare]
    target = {c: c for c in range(_LARGE + 1)}
    # past 4x only where no box is drawn pixel by pixel, within a budget of candidates, in class order
    budget = [roomy_budget if counts[_LARGE] == 0 else 0]

    def roomy(c, t):
        if counts[c] * _CLASS_AREA[t] > budget[0]:
            return False
        budget[0] -= counts[c] * _CLASS_AREA[t]
        return True
    left = []
    for c in rare:
        fits = [t for t in hosts if holds(t, c)]
        if fits:  # (the smallest; the first in class order among equal areas: min keeps the first)
            target[c] = min(fits, key=lambda t: _CLASS_AREA[t])
            continue
        roomier = sorted((t for t in hosts if contains(t, c)), key=lambda t: (_CLASS_AREA[t], t))
        t = next((t for t in roomier if roomy(c, t)), None)
        if t is None:
            left.append(c)
        else:
            target[c] = t
    if left:
        shared = max(c // top for c in left) * top + max(c % top for c in left)
        for c in left:
            target[c] = shared if holds(shared, c) or roomy(c, shared) else _LARGE
    starts = [sum(counts[:c]) for c in range(len(counts) + 1)]
    ids, new = [], [0] * len(counts)
    for t in range(_LARGE + 1):
        for c in range(_LARGE + 1):
            if target[c] == t:
                ids += order[starts[c]:starts[c + 1]].tolist()
                new[t] += counts[c]
    ids += order[starts[_CROSS]:starts[_CROSS + 1]].tolist()
    new[_CROSS] = counts[_CROSS]
    return ids, new


@pytest.mark.parametrize("seed", range(40))
def test_rare_classes_fold_as_the_rule_says(seed):
    """The folding of rare dense classes (written for speed: a precomputed host list, the new order
    cut into runs of the old) against the rule spelled out class by class, on random class sizes:
    none rare, all rare, with and without boxes drawn pixel by pixel and near-plane crossings."""
    from texrelief.raster import _CROSS, _DROPPED, _LARGE, MIN_DENSE_CANDIDATES, _merge_rare
    g = torch.Generator().manual_seed(seed)
    counts = [0] * (_DROPPED + 1)
    populated = torch.randperm(_LARGE, generator=g)[:int(torch.randint(1, _LARGE, (), generator=g))].tolist()
    big = MIN_DENSE_CANDIDATES if seed % 4 else 1  # every fourth case: every dense class rare or none
    for c in populated:
        counts[c] = int(torch.randint(1, 2 * big + 2 if seed % 8 else 4 * MIN_DENSE_CANDIDATES,
                                      (), generator=g))
    counts[_LARGE] = int(torch.randint(0, 3, (), generator=g)) * (seed % 3)
    counts[_CROSS] = int(torch.randint(0, 4, (), generator=g)) * (seed % 2)
    if seed == 0:  # only a few small boxes (1x1, 1x2, 2x1, 2x2 blocks), all rare: they share one block
        counts = [0] * (_DROPPED + 1)
        counts[0], counts[1], counts[8], counts[_CROSS] = 5, 3, 2, 1
    kept = sum(counts[:_DROPPED])
    order = torch.randperm(kept, generator=g)  # any triangle numbers, sorted by class in this order
    got, new = _merge_rare(order, list(counts), PIXELS)
    want, want_new = _merge_rare_plainly(order, counts)
    assert got.tolist() == want and new == want_new and sum(new) == kept
    if seed == 0:  # (the case is what it says: all drawn with the 2x2 class, crossings last)
        assert new[9] == 10 and new[_CROSS] == 1 and sum(new) == 11


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_candidate_tests_draw_what_every_threshold_and_the_depth_range_allow(dtype, device):
    """The rasterizer's candidate tests (dense blocks and pixel by pixel) skip the sum's threshold
    ``S > thr_3`` (see raster._EDGE_THR); its z-buffer is still, bit for bit, that of testing every
    (triangle, pixel centre) pair with all four thresholds and the depth range, brute force from
    the same set-up records: triangles small and large, of both orientations, degenerate (three
    equal corners, or in a line), wholly behind the near plane, crossing it, behind the eye, with a
    corner at infinity or NaN, past the image, and with corners on pixel centres (edges through
    centres: the tie rule decides those)."""
    from texrelief import raster as R
    h, w = 32, 64  # (powers of two: pixel centres exact in NDC)
    g = torch.Generator().manual_seed(23)
    n = 3000
    tri = torch.empty(n, 3, 3, dtype=dtype)
    tri[..., 2] = torch.rand(n, 3, generator=g, dtype=dtype) * 6 + 0.02  # w: in front
    centre = torch.rand(n, 1, 2, generator=g, dtype=dtype) * 2.6 - 1.3  # (some past the image)
    size = torch.where(torch.rand(n, 1, 1, generator=g) < 0.9, 0.04, 0.8).to(dtype)  # small and large
    tri[..., :2] = (centre + size * (torch.rand(n, 3, 2, generator=g, dtype=dtype) - 0.5)) * tri[..., 2:]
    tri[:40] = tri[:40, :1]  # three equal corners
    tri[40:80, 2] = (tri[40:80, 0] + tri[40:80, 1]) / 2  # a corner halfway between the others: in a line
    tri[80:200, :, 2] = torch.rand(120, 3, generator=g, dtype=dtype) * 0.009  # behind the near plane
    tri[200:300, :, 2] *= -1  # behind the eye
    tri[300:500, 0, 2] = -tri[300:500, 0, 2]  # crossing the near plane, a corner behind the eye
    tri[520:800, 0] *= 0.006 / tri[520:800, 0, 2:]  # crossing it, a corner (on screen) between the eye and it
    tri[500:510, 1, 0] = float("inf")
    tri[510:520, 2, 1] = float("nan")
    # corners on pixel centres, w 1 or 2 (exact): edges along rows, columns and diagonals of centres
    corner = torch.randint(0, 60, (200, 1, 2), generator=g) + torch.randint(-4, 5, (200, 3, 2), generator=g)
    tri[800:1000, :, 0] = (2 * corner[..., 0] + 1).to(dtype) / w - 1
    tri[800:1000, :, 1] = 1 - (2 * corner[..., 1] + 1).to(dtype) / h
    tri[800:1000, :, 2] = torch.randint(1, 3, (200, 1), generator=g).to(dtype)
    tri[800:1000, :, :2] *= tri[800:1000, :, 2:]
    view = torch.randint(0, 2, (n,), generator=g)
    tid = torch.arange(n)
    zbuf = R.new_zbuffer(2, h, w, device)
    R.rasterize_triangles(tri.to(device), view.to(device), tid.to(device), h, w, zbuf)
    # brute force: the records of rasterize_triangles' set-up, every pixel of both views
    p = tri.permute(2, 1, 0).contiguous()
    vrec = R._vertex_records(p[0], p[1], p[2], h, w)
    rec, _ = R._setup(vrec[:, 0], vrec[:, 1], vrec[:, 2], view, tid, h, w)
    rows, cols = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
    px, py = R.pixel_centre_ndc(cols.reshape(-1, 1), rows.reshape(-1, 1), w, h, dtype)  # (HW, 1)
    e = torch.stack([R._edge_values(rec[k], rec[4 + k], rec[8 + k], px, py) for k in range(4)])  # (4, HW, n)
    depth = (rec[R._ADET] / e[3]).to(torch.float32)
    drawn = (e > rec[R._THR, None]).all(0) & (depth >= 0.01) & (depth <= 100.0)  # (HW, n)
    # SCENE.md's key: the depth's float32 bits above the id, nearest first
    keys = torch.where(drawn, (depth.view(torch.int32).to(torch.int64) << 32) | tid, R.EMPTY)
    want = torch.full((2, h * w), R.EMPTY, dtype=torch.int64)
    for v in range(2):
        want[v] = keys[:, view == v].amin(1)
    got = zbuf.view(2, h * w).cpu()
    not_ok = rec[R._THR.stop - 1] == float("inf")
    assert not_ok[:40].all() and not_ok[80:300].all() and not_ok[40:80].any()  # (the cases are there)
    assert (got != R.EMPTY).sum() > 500
    # (pairs that only the depth range turns away are there: the ones in front of the near plane)
    assert ((e[:3] > rec[R._EDGE_THR, None]).all(0) & (depth < 0.01)).sum() > 20
    # (and centres on an edge, covered by the tie rule alone)
    assert (drawn & (e[:3] == 0).any(0)).sum() > 50
    assert torch.equal(got, want)
