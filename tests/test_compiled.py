"""The opt-in ``torch.compile`` path gives the eager result (same pixels drawn, same values to rounding).

Compilation takes tens of seconds on a small CPU machine, so this is one test over the stages a
render compiles (rasterizer set-up, candidate tests, fine-grid cull, G-buffer, parallax and shadow
marches, Phong) with two
scenes that between them reach every compiled function.
"""
import torch

from texrelief import Cameras, Material, Parallax, Scene, Shadows, render


def test_compiled_render_matches_eager():
    cams = Cameras.orbit(3, elevation=35.0, distance=2.8, width=48, height=40)
    stones = Material.preset("stones", size=64)
    scenes = [Scene(material=stones, grid=12),  # coarse: boxes of several pixels
              Scene(material=stones, grid=90, normal="geometry",  # fine: the screen-space pre-test is on
                    parallax=Parallax(mode="occlusion", layers=8), shadows=Shadows(enabled=True))]
    for scene in scenes:
        eager = render(scene, cams)
        comp = render(scene, cams, compile=True)
        assert eager.mask.any() and (~eager.mask).any()
        assert torch.equal(comp.mask, eager.mask)
        for f in ("rgb", "depth", "position", "normal", "uv"):
            assert torch.allclose(getattr(comp, f), getattr(eager, f), atol=1e-4), f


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
