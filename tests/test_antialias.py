"""Anti-aliasing (image.samples): sub-pixel sample positions and the box-filtered resolve."""
import math

import pytest
import torch

from texrelief import Cameras, Material, Phong, Scene, render, scene_from_dict
from texrelief.render import sample_offsets


def test_sample_patterns_are_inside_the_pixel_and_centred():
    for s in (1, 2, 4, 9, 16):
        offs = torch.tensor(sample_offsets(s))
        assert offs.shape == (s, 2) and (offs.abs() < 0.5).all()
        assert torch.allclose(offs.mean(0), torch.zeros(2), atol=1e-12)
    # the rotated grid: 4 distinct columns and 4 distinct rows
    o = torch.tensor(sample_offsets(4))
    assert o[:, 0].unique().numel() == 4 and o[:, 1].unique().numel() == 4


def test_pixel_offset_moves_the_sample_point():
    """A top-down view of a flat square: the uv at an offset sample is the analytic one."""
    fov = math.degrees(2 * math.atan(1 / 3))
    scene = Scene(material=Material.neutral(dtype=torch.float64), grid=3)
    base = Cameras.look_at((0, 3, 0), (0, 0, 0), (0, 0, -1), fov, 10, 10, dtype=torch.float64)
    dx, dy = 0.3, -0.2
    res = render(scene, base.with_pixel_offset(dx, dy))
    c = torch.arange(10, dtype=torch.float64)
    u = (c + 0.5 + dx) / 10  # columns go along +x = +u
    v = 1 - (c + 0.5 + dy) / 10  # rows go down = -v
    assert torch.allclose(res.uv[0, 0], u.expand(10, 10), atol=1e-12)
    assert torch.allclose(res.uv[0, 1], v[:, None].expand(10, 10), atol=1e-12)


def test_coverage_of_an_edge_pixel_is_the_area_fraction():
    """The square's left edge runs through pixel column 2 at 70% of its width: 16 samples see 25%
    (the stratified 4x4 grid puts sample columns at 1/8, 3/8, 5/8, 7/8: one of four is right of 0.7)."""
    w = 32
    half = 1.0 / (1 - 2 * 2.7 / w)  # the view spans [-half, half] in x, so x = -1 sits at column 2.7
    fov = math.degrees(2 * math.atan(half / 3))
    cams = Cameras.look_at((0, 3, 0), (0, 0, 0), (0, 0, -1), fov, w, w, dtype=torch.float64)
    mat = Material.neutral(dtype=torch.float64)
    one = render(Scene(material=mat, grid=2, phong=Phong(ka=1, kd=0, ks=0)), cams)
    aa = render(Scene(material=mat, grid=2, phong=Phong(ka=1, kd=0, ks=0), samples=16), cams)
    row = w // 2
    assert one.mask[0, row, 2] == 0 and one.mask[0, row, 3] == 1  # the centre of column 2 is outside
    assert aa.coverage[0, row, 2].item() == pytest.approx(0.25)  # 1 of 4 sample columns is right of 0.7
    assert aa.rgb[0, 0, row, 2].item() == pytest.approx(0.25)   # white surface on black: rgb = coverage
    assert aa.coverage[0, row, 5].item() == 1 and aa.coverage[0, row, 0].item() == 0
    # float buffers are the mean over the drawn samples: the uv of a covered pixel stays a real uv
    assert 0 < aa.uv[0, 0, row, 2].item() < 0.01


def test_samples_from_the_scene_file_and_bad_values():
    from texrelief import SceneError
    scene, _ = scene_from_dict({"image": {"samples": 4}})
    assert scene.samples == 4
    with pytest.raises(SceneError, match="image.samples: expected 1, 2 or a perfect square"):
        scene_from_dict({"image": {"samples": 3}})
    with pytest.raises(SceneError, match="image.samples"):
        scene_from_dict({"image": {"samples": 0}})


def test_antialiasing_smooths_a_staircase():
    """A slanted edge: with 16 samples the edge pixels take intermediate values, without only 0/1."""
    cams = Cameras.look_at((0.3, 3, 0), (0.3, 0, 0), (0.35, 0, -1), 30, 48, 48, dtype=torch.float64)
    mat = Material.neutral(dtype=torch.float64)
    sc = dict(material=mat, grid=1, phong=Phong(ka=1, kd=0, ks=0))
    one = render(Scene(**sc), cams).rgb[0, 0]
    aa = render(Scene(**sc, samples=16), cams).rgb[0, 0]
    assert ((one < 1e-12) | (one > 1 - 1e-12)).all()
    mid = ((aa > 0.01) & (aa < 0.99)).sum()
    assert mid > 20  # the edge pixels are blended
    assert (aa - one).abs().sum() < 0.6 * mid  # and only they change
