"""Differentiability of render(): float64 gradchecks on tiny scenes.

Every scene is chosen so that the surface fills the image in every view and no
pixel centre sits on a triangle edge: visibility (which triangle a pixel
shows, whether it is drawn) is discrete and not differentiable, so the checks
stay inside one visibility configuration. The loss is the rgb image weighted
by a fixed random tensor, so that every pixel and channel counts with its own
weight. Colours are kept strictly inside (0, 1) (the final clamp would cut
the gradient) and the shininess low (8), so the finite differences of
gradcheck (eps 1e-6) are well conditioned. The tolerance atol = 1e-5 is
gradcheck's finite-difference error on these piecewise-smooth functions
(bilinear fetches have kinks at texel centres; the marching parallax modes
switch between layers), well below any real gradient.
"""

import pytest
import torch

from texrelief import Cameras, Light, Material, Parallax, Phong, Scene, render
from texrelief.shading import phong

F64 = torch.float64
H, W = 5, 6
ATOL = 1e-5
PHONG = Phong(ka=0.2, kd=0.5, ks=0.25, shininess=8.0)
EYES = ((0.13, 1.4, 0.31), (-0.21, 1.3, -0.17))
LIGHTS = (Light(position=(0.6, 1.8, 0.9)),)


def gen(seed):
    return torch.Generator().manual_seed(seed)


def maps(device):
    """Tiny random maps (4 x 4), away from the [0, 1] ends."""
    g = gen(0)
    albedo = 0.2 + 0.5 * torch.rand(3, 4, 4, generator=g, dtype=F64)
    height = 0.25 + 0.5 * torch.rand(1, 4, 4, generator=g, dtype=F64)
    tilt = 0.5 + 0.3 * (torch.rand(2, 4, 4, generator=g, dtype=F64) - 0.5)
    normal = torch.cat([tilt, torch.full((1, 4, 4), 0.95, dtype=F64)])
    ao = 0.4 + 0.5 * torch.rand(1, 4, 4, generator=g, dtype=F64)
    return {k: v.to(device) for k, v in dict(albedo=albedo, height=height, normal=normal, ao=ao).items()}


def cameras(device, eye=None):
    eye = torch.tensor(EYES, dtype=F64, device=device) if eye is None else eye
    return Cameras.look_at(eye, (0.03, 0.0, -0.02), fov_y=30, width=W, height=H, dtype=F64, device=device)


def weights(device):
    return torch.rand(len(EYES), 3, H, W, generator=gen(1), dtype=F64).to(device)


def scene(material, **kw):
    kw.setdefault("grid", 3)
    kw.setdefault("phong", PHONG)
    kw.setdefault("lights", LIGHTS)
    return Scene(material=material, **kw)


def loss_of(make_scene, device, cams=None):
    w = weights(device)

    def loss(*xs):
        res = render(make_scene(*xs), cams if cams is not None else cameras(device))
        assert res.mask.all(), "the surface must fill the image (visibility is not differentiable)"
        assert ((res.rgb > 0) & (res.rgb < 1)).all(), "the final clamp must not be active"
        return (res.rgb * w).sum()
    return loss


def leaf(t):
    return t.detach().clone().requires_grad_()


# ----------------------------------------------------------------------------- maps


def test_material_from_tensors_keeps_the_graph(device):
    m = maps(device)
    a = leaf(m["albedo"])
    mat = Material.from_tensors(albedo=a, dtype=F64)
    assert mat.albedo.requires_grad and mat.albedo.grad_fn is not None
    mat.albedo.sum().backward()
    assert torch.equal(a.grad, torch.ones_like(a))


def test_gradcheck_albedo(device):
    m = maps(device)
    f = loss_of(lambda a: scene(Material.from_tensors(albedo=a, height=m["height"], dtype=F64), normal="geometry"),
                device)
    assert torch.autograd.gradcheck(f, (leaf(m["albedo"]),), atol=ATOL)


def test_gradcheck_height_displacement(device):
    """Displacement: the height moves the vertices (position, uv of the drawn point) and the geometry normals."""
    m = maps(device)
    h = leaf(m["height"])
    f = loss_of(lambda t: scene(Material.from_tensors(albedo=m["albedo"], height=t, dtype=F64), normal="geometry"),
                device)
    f(h).backward()
    assert h.grad.abs().sum() > 0
    assert torch.autograd.gradcheck(f, (leaf(m["height"]),), atol=ATOL)


@pytest.mark.parametrize("mode", ["offset", "offset_limited", "steep", "occlusion", "relief"])
def test_gradcheck_height_parallax(mode, device):
    """Parallax: the height moves uv', where albedo, normal and ao are fetched."""
    m = maps(device)
    par = Parallax(mode=mode, layers=8, discard=False)

    def make(t):
        return scene(Material.from_tensors(albedo=m["albedo"], height=t, normal=m["normal"], dtype=F64),
                     normal="map", parallax=par)
    f = loss_of(make, device)
    h = leaf(m["height"])
    out = f(h)
    if mode == "steep":
        # uv' = uv + H_k v_t.xy / (2 v_t.z) with H_k a layer height: piecewise constant in h, so
        # d rgb / d h = 0 wherever it exists (no graph at all)
        assert not out.requires_grad
    else:
        out.backward()
        assert h.grad.abs().sum() > 0
    if mode == "relief":
        # relief's value is a bisection midpoint (piecewise constant in h: finite differences see 0),
        # so it carries the implicit gradient of the true root instead; test_relief_implicit_gradient
        # checks that against the analytic root
        return
    assert torch.autograd.gradcheck(f, (h,), atol=ATOL)


def test_relief_implicit_gradient_is_the_roots():
    """On a height ramp h(u) = a + b u the root of H = s h(u0 + H du) is H = s (a + b u0) / (1 - s b du):
    relief's gradient in s equals the derivative of that root (the bisection value alone would give 0)."""
    from texrelief.parallax import march
    from texrelief.sampling import PointSampler, prepare
    w = 64
    u_c = (torch.arange(w, dtype=F64) + 0.5) / w
    a, b = 0.2, 0.6
    tex = (a + b * u_c).view(1, 1, 1, w).expand(1, 1, 4, w)
    fetch = PointSampler(prepare(tex))
    uv = torch.tensor([[0.3, 0.5], [0.45, 0.5], [0.6, 0.5]], dtype=F64)
    v_t = torch.nn.functional.normalize(torch.tensor([[0.5, 0.0, 0.6]], dtype=F64), dim=-1).expand(3, 3)
    s = torch.tensor(0.2, dtype=F64, requires_grad=True)
    out = march(uv, v_t, fetch, s, layers=32, refine="bisect")
    du = v_t[0, 0] / (2 * v_t[0, 2])
    u0 = uv[:, 0]
    root = s * (a + b * u0) / (1 - s * b * du)
    # the value is the bisection's (within s / 32 / 2^8 of the root in height)
    assert torch.allclose(out[:, 0], u0 + root.detach() * du, atol=0.2 / 32 / 2 ** 8 * float(du) * 1.01)
    g, = torch.autograd.grad(out[:, 0].sum(), s)
    want, = torch.autograd.grad((u0 + root * du).sum(), s)
    # df/ds is evaluated at the bisection value, within 2^-8 of a layer of the root: ~1e-4 relative
    assert torch.allclose(g, want, rtol=1e-3)


def test_gradcheck_normal_map(device):
    m = maps(device)
    f = loss_of(lambda n: scene(Material.from_tensors(albedo=m["albedo"], normal=n, dtype=F64), normal="map"), device)
    assert torch.autograd.gradcheck(f, (leaf(m["normal"]),), atol=ATOL)


def test_gradcheck_ao_map(device):
    m = maps(device)
    f = loss_of(lambda a: scene(Material.from_tensors(albedo=m["albedo"], ao=a, dtype=F64), normal="map", ao=True),
                device)
    assert torch.autograd.gradcheck(f, (leaf(m["ao"]),), atol=ATOL)


# ----------------------------------------------------------------------------- camera

@pytest.mark.parametrize("kind", ["displacement", "occlusion"])
def test_gradcheck_camera_eye(kind, device):
    """The drawn point is the pixel ray's intersection with the drawn triangle: smooth in the eye."""
    m = maps(device)
    if kind == "displacement":
        sc = scene(Material.from_tensors(**m, dtype=F64), normal="geometry")
    else:
        sc = scene(Material.from_tensors(**m, dtype=F64), normal="map",
                   parallax=Parallax(mode="occlusion", layers=8, discard=False))
    w = weights(device)

    def f(eye):
        res = render(sc, cameras(device, eye))
        assert res.mask.all() and ((res.rgb > 0) & (res.rgb < 1)).all()
        return (res.rgb * w).sum()
    assert torch.autograd.gradcheck(f, (torch.tensor(EYES, dtype=F64, device=device, requires_grad=True),),
                                    atol=ATOL)


# ----------------------------------------------------------------------------- scene constants
# height_scale, the light position and the Phong constants may be one-element tensors in Scene / Light /
# Phong (validation reads their value), so they carry gradients through the whole render.


def test_gradcheck_height_scale(device):
    m = maps(device)
    mat = Material.from_tensors(albedo=m["albedo"], height=m["height"], dtype=F64)
    f = loss_of(lambda s: scene(mat, normal="geometry", height_scale=s), device)
    assert torch.autograd.gradcheck(f, (torch.tensor(0.2, dtype=F64, device=device, requires_grad=True),),
                                    atol=ATOL)


def test_gradcheck_light_position(device):
    m = maps(device)
    mat = Material.from_tensors(albedo=m["albedo"], height=m["height"], dtype=F64)
    f = loss_of(lambda p: scene(mat, normal="geometry", lights=(Light(position=p),)), device)
    assert torch.autograd.gradcheck(f, (torch.tensor(LIGHTS[0].position, dtype=F64, device=device,
                                                     requires_grad=True),), atol=ATOL)


def test_gradcheck_phong_constants(device):
    m = maps(device)
    mat = Material.from_tensors(albedo=m["albedo"], height=m["height"], dtype=F64)
    f = loss_of(lambda k: scene(mat, normal="geometry", phong=Phong(ka=k[0], kd=k[1], ks=k[2], shininess=k[3])),
                device)
    k = torch.tensor([PHONG.ka, PHONG.kd, PHONG.ks, PHONG.shininess], dtype=F64, device=device, requires_grad=True)
    assert torch.autograd.gradcheck(f, (k,), atol=ATOL)


def test_gradcheck_phong_stage_in_light_and_constants(device):
    """shading.phong() alone: differentiable in the light position and every Phong constant."""
    g = gen(2)
    n = 12
    pos = torch.cat([torch.rand(n, 1, generator=g, dtype=F64) - 0.5, 0.1 * torch.rand(n, 1, generator=g, dtype=F64),
                     torch.rand(n, 1, generator=g, dtype=F64) - 0.5], 1).to(device)
    nrm = torch.nn.functional.normalize(torch.tensor([0.0, 1.0, 0.0], dtype=F64) + 0.3 * torch.rand(n, 3, generator=g,
                                                                                                    dtype=F64), dim=-1)
    nrm = nrm.to(device)
    alb = (0.2 + 0.5 * torch.rand(n, 3, generator=g, dtype=F64)).to(device)
    ao = (0.5 + 0.5 * torch.rand(n, 1, generator=g, dtype=F64)).to(device)
    eye = torch.tensor([0.2, 1.5, 0.4], dtype=F64, device=device)

    def f(light, ka, kd, ks, e):
        return phong(pos, nrm, alb, eye, [("point", light, (1.0, 1.0, 1.0))], ka, kd, ks, e, ao=ao)
    args = (torch.tensor([0.6, 1.8, 0.9], dtype=F64, device=device),
            torch.tensor(0.2, dtype=F64, device=device), torch.tensor(0.5, dtype=F64, device=device),
            torch.tensor(0.25, dtype=F64, device=device), torch.tensor(8.0, dtype=F64, device=device))
    args = tuple(a.requires_grad_() for a in args)
    out = f(*args)
    assert ((out > 0) & (out < 1)).all()
    assert torch.autograd.gradcheck(f, args, atol=ATOL)
