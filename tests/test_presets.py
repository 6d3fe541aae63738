"""Tests of texrelief.presets: the built-in procedural stones and bricks."""
import math

import numpy as np
import pytest
import torch

from texrelief import presets
from texrelief._checks import TexreliefError
from texrelief.maps import ao_from_height, normal_from_height
from texrelief.materials import Material
from texrelief.presets import PRESETS, preset, save_preset


def luminance(albedo):
    return (0.299 * albedo[:, 0] + 0.587 * albedo[:, 1] + 0.114 * albedo[:, 2])[0]


@pytest.fixture(scope="module")
def stones():
    return preset("stones", size=128)


@pytest.fixture(scope="module")
def bricks():
    return preset("bricks", size=256)


def test_presets_listed():
    assert PRESETS == ("stones", "bricks")


@pytest.mark.parametrize("name", PRESETS)
def test_default_size_shapes_ranges(name):
    m = preset(name)
    assert isinstance(m, Material) and m.name == name
    assert m.given == ("albedo", "height", "normal", "ao")
    for n, c in (("albedo", 3), ("height", 1), ("normal", 3), ("ao", 1)):
        t = getattr(m, n)
        assert t.shape == (1, c, 512, 512), n
        assert t.dtype == torch.float32 and t.device.type == "cpu"
        assert torch.isfinite(t).all() and t.min() >= 0 and t.max() <= 1, n
    # Real relief and real colour, not a constant.
    assert m.height.std() > 0.1 and m.albedo.std() > 0.05
    assert m.ao.min() < 0.7 and m.ao.max() == 1


@pytest.mark.parametrize("name", PRESETS)
def test_deterministic_and_derived_maps(name):
    a, b = preset(name, size=64), preset(name, size=64)
    for n in ("albedo", "height", "normal", "ao"):
        assert torch.equal(getattr(a, n), getattr(b, n)), n
    # Normal and AO are those of the height map at the default height scale.
    assert torch.equal(a.normal, normal_from_height(a.height, 0.2))
    assert torch.equal(a.ao, ao_from_height(a.height, 0.2))


@pytest.mark.parametrize("name", PRESETS)
def test_small_odd_sizes_and_dtype(name):
    for s in (8, 9, 31):
        m = preset(name, size=s)
        assert m.albedo.shape == (1, 3, s, s) and m.ao.shape == (1, 1, s, s)
    m = preset(name, size=16, dtype=torch.float64)
    assert all(getattr(m, n).dtype == torch.float64 for n in ("albedo", "height", "normal", "ao"))
    # The same picture as in float32 (generated once, then converted).
    assert torch.allclose(m.height.float(), preset(name, size=16).height)


@pytest.mark.parametrize("name", PRESETS)
def test_same_picture_at_any_size(name):
    # Features are defined in texture coordinates: a 256 map averaged 2 x 2 is the
    # 128 map up to the point-sampled sharp edges (mean 0.011 stones, 0.020 bricks).
    # (The generator alone: no AO needed.)
    big = presets._GENERATORS[name](256)[1][None, None]
    small = presets._GENERATORS[name](128)[1][None, None]
    down = torch.nn.functional.avg_pool2d(big, 2)
    assert (down - small).abs().mean() < 0.03


@pytest.mark.parametrize("name", PRESETS)
def test_tileable(name):
    # Across the wrap-around seam the maps change no more than between neighbours inside.
    m = preset(name, size=128)
    for n in ("albedo", "height"):
        t = getattr(m, n)[0]
        for dim in (1, 2):
            inner = (t.narrow(dim, 1, t.shape[dim] - 1) - t.narrow(dim, 0, t.shape[dim] - 1)).abs()
            seam = (t.narrow(dim, 0, 1) - t.narrow(dim, t.shape[dim] - 1, 1)).abs()
            assert seam.max() <= inner.max() + 1e-6, (n, dim)
            assert seam.mean() <= 3 * inner.mean(), (n, dim)


def test_stones_dark_gaps_bright_stones(stones):
    h = stones.height[0, 0]
    lum = luminance(stones.albedo)
    gaps, tops = h < 0.12, h > 0.6
    assert 0.05 < gaps.float().mean() < 0.4        # a network of gaps, mostly stone
    assert tops.float().mean() > 0.3
    assert lum[gaps].mean() < 0.5 * lum[tops].mean()
    # Varied colours: the stones are not all one grey.
    rgb = stones.albedo[0][:, tops]
    assert rgb.std(dim=1).min() > 0.04
    assert (rgb[0] - rgb[2]).mean() > 0.01         # warm (brown / beige) on average


def brute_power_cells(s, sites, weight, soft):
    """Power diagram by brute force: every site and its 8 periodic copies."""
    n = sites.shape[0]
    x = (torch.arange(s, dtype=torch.float64) + 0.5) / s
    yy, xx = torch.meshgrid(x, x, indexing="ij")
    cy, cx, cw, cid = [], [], [], []
    for a in range(n):
        for b in range(n):
            for oy in (-1, 0, 1):
                for ox in (-1, 0, 1):
                    cy.append(float(sites[a, b, 0]) + oy)
                    cx.append(float(sites[a, b, 1]) + ox)
                    cw.append(float(weight[a, b]))
                    cid.append(a * n + b)
    cy, cx, cw = (torch.tensor(v, dtype=torch.float64)[:, None, None] for v in (cy, cx, cw))
    dy, dx = cy - yy, cx - xx
    p = dy ** 2 + dx ** 2 - cw
    best = p.argmin(0, keepdim=True)
    sep = torch.sqrt((dy - dy.gather(0, best)) ** 2 + (dx - dx.gather(0, best)) ** 2)
    e = ((p - p.gather(0, best)) / (2 * sep)).masked_fill(sep < 1e-12, math.inf)
    hard = e.min(0, keepdim=True).values
    edge = hard[0] - soft * torch.log(torch.exp((hard - e) / soft).sum(0))
    return torch.tensor(cid)[best[0]], edge


def stone_layout():
    gen = torch.Generator().manual_seed(presets._STONES_SEED)
    return presets._stone_sites(gen)


def test_stone_cells_match_brute_force():
    sites, weight = stone_layout()
    cell, edge = presets._power_cells(48, sites, weight, soft=0.006)
    cell_ref, edge_ref = brute_power_cells(48, sites, weight, soft=0.006)
    assert torch.equal(cell, cell_ref)
    # float32 inside the fast op: 1e-4 uv is 0.05 texel at 512.
    assert (edge - edge_ref).abs().max() < 1e-4


def test_stones_high_in_the_middle_low_at_the_border(stones):
    s = stones.height.shape[-1]
    sites, weight = stone_layout()
    cell, edge = presets._power_cells(s, sites, weight, soft=0.006)   # checked just above
    h = stones.height[0, 0].double()
    border = edge < 0.001                          # within a texel of two stones' boundary
    assert h[border].max() < 0.25
    highs = []
    for c in cell.unique():
        inside = cell == c
        if inside.sum() < 30:                      # a stone too small to hold a dome
            continue
        middle = inside & (edge >= 0.8 * edge[inside].max())
        highs.append(h[middle].mean())
        assert h[middle].mean() > h[inside & (edge < 0.5 * edge[inside].max())].mean()
    assert len(highs) > 40 and min(highs) > 0.6


def test_bricks_running_bond(bricks):
    h = bricks.height[0, 0]
    s = h.shape[0]
    rows, cols = presets._BRICK_ROWS, presets._BRICK_COLS
    rh, bw = s // rows, s // cols                  # texels per brick row / brick width
    for r in range(rows):
        mid = h[r * rh + rh // 2 - 2: r * rh + rh // 2 + 2]          # rows through the bricks' middle
        # horizontal mortar joint between row r - 1 and r (wraps at r = 0)
        joint = h[[r * rh - 1, r * rh]]
        assert joint.mean() < 0.25, r
        assert mid.mean() > 0.7, r
        for c in range(cols):
            j = c * bw + (bw // 2 if r % 2 else 0)   # vertical joints, half a brick over on odd rows
            k = (j + bw // 2) % s                    # the middle of a brick
            assert mid[:, [j - 1, j]].max() < 0.3, (r, c)
            assert mid[:, [k - 1, k]].min() > 0.75, (r, c)


def test_bricks_colours(bricks):
    h = bricks.height[0, 0]
    rgb = bricks.albedo[0]
    brick, mortar = rgb[:, h > 0.75], rgb[:, h < 0.2]
    assert (brick[0] - brick[1]).mean() > 0.2       # reddish
    assert brick[0].mean() > brick[2].mean() + 0.25
    assert (mortar.max(0).values - mortar.min(0).values).mean() < 0.08   # grey
    assert mortar.mean() > brick.mean() + 0.2       # light mortar
    # per-brick variation: the bricks' mean colours differ
    s = h.shape[0]
    means = torch.stack([rgb[0, r * s // 8 + 10: r * s // 8 + 22, c * s // 4 + 20: c * s // 4 + 44].mean()
                         for r in range(0, 8, 2) for c in range(4)])
    assert means.std() > 0.02


@pytest.mark.parametrize("bad, match", [
    ("marble", r"unknown preset 'marble' \(expected one of stones, bricks\)"),
    ("Stones", "'Stones'"),
    (None, "None"),
])
def test_unknown_name(bad, match):
    with pytest.raises(TexreliefError, match=match):
        preset(bad)


@pytest.mark.parametrize("size, match", [(7, r"size.*\[8, inf\].*7"), (True, "integer"), ("64", "integer")])
def test_bad_size(size, match):
    with pytest.raises(TexreliefError, match=match):
        preset("stones", size=size)


def test_material_preset_entry_point():
    assert torch.equal(Material.preset("bricks", size=16).albedo, preset("bricks", size=16).albedo)


def test_save_preset_round_trip(tmp_path):
    import imageio.v3 as iio

    paths = save_preset("stones", tmp_path / "out", size=24)
    assert sorted(paths) == ["albedo", "ao", "height", "normal"]
    m = preset("stones", size=24)
    for n, dtype, scale in (("albedo", np.uint8, 255), ("height", np.uint16, 65535),
                            ("normal", np.uint8, 255), ("ao", np.uint8, 255)):
        img = iio.imread(paths[n])
        assert img.dtype == dtype, n
        want = np.floor(getattr(m, n)[0].permute(1, 2, 0).double().numpy() * scale + 0.5).astype(dtype)
        if want.shape[2] == 1:
            want = want[:, :, 0]
        assert np.array_equal(img, want), n
