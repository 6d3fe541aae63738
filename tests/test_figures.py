"""`texrelief figures`: every figure of the report is written, and each panel pair differs where the
report says it should; the parallax study answers the open question with numbers."""
import json
import math
import os
import re
import subprocess
import sys

import numpy as np
import pytest
import torch

import imageio.v3 as iio

from texrelief import load_scene, render
from texrelief.figures import FIGURE_KEYS, make_figures
from texrelief.output import to_uint8
from texrelief.study import MODES, parallax_study

SIZE = 96
TEXTURE = 256
STUDY = {"elevations": [10, 90], "size": 64, "grid": 300, "presets": ["bricks"]}
EXPECTED = ["fig04_phong_halo", "fig05_displacement_grids", "fig07_normal_mapping", "fig08_ambient_occlusion",
            "fig09_ambient_occlusion_zoom", "fig11_parallax", "fig12_grazing_leaks", "fig13_vz_division",
            "fig14_discard", "fig15_marching_vs_truth"]


@pytest.fixture(scope="module")
def figs(tmp_path_factory):
    out = tmp_path_factory.mktemp("figs") / "out"
    fs = make_figures(out, size=SIZE, fine_grid=300, texture_size=TEXTURE, study_options=STUDY, timing_repeats=1,
                      keep_results=True, progress=False)
    return fs


def panels(fs, number):
    f = fs.figure(number)
    return {p.key: p for p in f.panels}


def test_every_figure_panel_scene_and_index_is_written(figs):
    out = figs.out_dir
    assert [f.key for f in figs.figures] == EXPECTED
    assert [f.number for f in figs.figures] == list(FIGURE_KEYS)
    for name in figs.files:
        assert os.path.isfile(os.path.join(out, name)), name
    for f in figs.figures:
        img = iio.imread(os.path.join(out, f.file))
        assert img.ndim == 3 and img.shape[2] == 3 and img.dtype == np.uint8
        n = len(f.panels) + len(f.extras)
        assert img.shape[1] >= min(n, f.cols) * SIZE and img.shape[0] >= math.ceil(n / f.cols) * SIZE
        for p in f.panels:
            d = json.load(open(os.path.join(out, p.json_file)))
            assert d["material"] == {"preset": p.preset, "size": TEXTURE}
            assert p.json_file.startswith(f.key + ".")
    index = open(figs.index).read()
    for f in figs.figures:
        assert f"]({f.file})" in index
        cap = [ln for ln in index.splitlines() if ln.startswith(f"**Fig. {f.number}.**")]
        assert len(cap) == 1 and len(cap[0]) > 80
        for p in f.panels:
            assert f"({p.json_file})" in cap[0]
    assert "](parallax_error.png)" in index and "| 10° |" in index
    plot = iio.imread(os.path.join(out, "parallax_error.png"))
    assert plot.shape[0] > 200 and plot.shape[1] > 400


def test_a_panel_scene_file_rerenders_the_panel(figs):
    for number, key in (("13", "offset"), ("8", "ao")):
        p = panels(figs, number)[key]
        scene, cams = load_scene(os.path.join(figs.out_dir, p.json_file))
        res = render(scene, cams)
        assert torch.equal(res.mask, p.result.mask)
        assert torch.allclose(res.rgb, p.result.rgb, atol=1e-5), (number, key)


def test_panels_in_the_figure_png_are_the_renders(figs):
    f = figs.figure("7")
    img = iio.imread(os.path.join(figs.out_dir, f.file))
    right = f.panels[1].result.rgb[0].permute(1, 2, 0).numpy()
    crop = img[4 + SIZE // 2:4 + SIZE, 4 + SIZE + 4:4 + 2 * SIZE + 4]  # below the label
    assert np.array_equal(crop, to_uint8(right[SIZE // 2:]))


def test_fig4_flat_normals_give_one_specular_halo(figs):
    r = panels(figs, "4")["phong"].result
    assert torch.all(r.normal[:, 1][r.mask] == 1)
    lum = r.rgb.mean(1)[0]
    # the brightest pixels sit around the mirror point of the light: one compact blob in the lower half
    rows, cols = torch.nonzero(lum >= torch.quantile(lum[r.mask[0]], 0.995), as_tuple=True)
    assert rows.float().mean() > SIZE / 2
    assert rows.float().std() < SIZE / 8 and (cols.float() - SIZE / 2).abs().mean() < SIZE / 6


def test_fig5_times_both_grids_and_the_grids_differ_little(figs):
    f = figs.figure("5")
    assert set(f.facts) >= {"seconds_grid100", "seconds_grid300", "slowdown"}
    assert f.facts["seconds_grid100"] > 0 and f.facts["seconds_grid300"] > 0
    assert len(re.findall(r"rendered in \d+ ms", f.caption)) == 2
    p = panels(figs, "5")
    a, b = p["grid100"].result, p["grid300"].result
    assert p["grid100"].scene.grid == 100 and p["grid300"].scene.grid == 300
    assert p["grid100"].scene.displaced and p["grid100"].scene.normal == "flat"
    assert 0 < f.facts["pixels_differing"] < 0.5
    assert not torch.equal(a.position, b.position)


def test_fig7_normal_mapping_changes_the_normals_and_removes_the_halo(figs):
    p = panels(figs, "7")
    flat, mapped = p["phong"].result, p["normal_map"].result
    assert torch.equal(flat.mask, mapped.mask) and torch.equal(flat.position, mapped.position)
    m = flat.mask[0]
    assert torch.all(flat.normal[0, 1][m] == 1)
    assert (mapped.normal[0, 1][m] < 0.99).float().mean() > 0.3
    # the halo: flat normals mirror the light into one bright blob that normal mapping breaks up
    assert flat.rgb.amax() > 0.95
    hot_flat = (flat.rgb.mean(1)[0][m] > 0.8).float().mean()
    assert hot_flat > (mapped.rgb.mean(1)[0][m] > 0.8).float().mean()


@pytest.mark.parametrize("number,off,on", [("8", "no_ao", "ao"), ("9", "no_ao_zoom", "ao_zoom")])
def test_ao_darkens_exactly_the_occluded_texels(figs, number, off, on):
    p = panels(figs, number)
    a, b = p[off].result, p[on].result
    assert torch.equal(a.mask, b.mask) and torch.equal(a.uv, b.uv)
    m = b.mask
    ka = p[on].scene.phong.ka
    ao = b.ao
    assert torch.all(a.ao[m] == 1)
    diff = a.rgb - b.rgb  # what AO took away
    unclamped = (a.rgb < 1).all(1) & m
    want = ka * (1 - ao)[:, None] * b.albedo
    assert torch.allclose(diff.permute(0, 2, 3, 1)[unclamped], want.permute(0, 2, 3, 1)[unclamped], atol=2e-6)
    assert torch.all(diff.permute(0, 2, 3, 1)[m] >= -1e-6)
    occluded = m & (ao < 0.5)
    assert occluded.any()
    assert torch.all(diff.sum(1)[occluded] > 0)
    open_ = m & (ao == 1)
    assert torch.equal(a.rgb.permute(0, 2, 3, 1)[open_], b.rgb.permute(0, 2, 3, 1)[open_])


def test_fig8_zoom_is_on_an_area_that_ao_darkens(figs):
    p8, p9 = panels(figs, "8"), panels(figs, "9")
    whole = (p8["no_ao"].result.rgb - p8["ao"].result.rgb).mean()
    zoom = (p9["no_ao_zoom"].result.rgb - p9["ao_zoom"].result.rgb).mean()
    assert zoom > whole > 0
    for f in (figs.figure("8"), figs.figure("9")):  # relatively, AO darkens the occluded parts most
        assert f.facts["occluded"] > 3 * f.facts["open"] > 0


def _base_uv(r):
    x, z = r.position[:, 0], r.position[:, 2]
    return torch.stack([(x + 1) / 2, (1 - z) / 2], 1)


def test_fig11_offset_parallax_moves_the_lookups_not_the_geometry(figs):
    p = panels(figs, "11")
    a, b = p["none"].result, p["offset"].result
    assert torch.equal(a.mask, b.mask) and torch.equal(a.position, b.position)
    assert not p["offset"].scene.displaced
    m = a.mask
    shift = (b.uv - a.uv).norm(dim=1)[m]
    assert (shift > 1e-3).float().mean() > 0.5
    assert torch.allclose(a.uv.permute(0, 2, 3, 1)[m], _base_uv(a).permute(0, 2, 3, 1)[m], atol=1e-5)


def test_fig13_division_by_vz_scales_every_shift_by_1_over_vz(figs):
    p = panels(figs, "13")
    lim, off = p["offset_limited"].result, p["offset"].result
    cams = p["offset"].cameras
    assert torch.equal(lim.mask, off.mask)
    m = lim.mask
    base = _base_uv(lim)
    v = torch.nn.functional.normalize(cams.eye[:, :, None, None] - lim.position, dim=1)
    vz = v[:, 1]
    s_lim = (lim.uv - base).permute(0, 2, 3, 1)[m]
    s_off = (off.uv - base).permute(0, 2, 3, 1)[m]
    assert torch.allclose(s_off, s_lim / vz[m][:, None], atol=2e-4)
    assert (vz[m] < 0.55).all() and vz[m].median() < 0.35  # a grazing view: shifts 2x-9x longer with the division
    assert s_off.norm(dim=1).mean() > 2.5 * s_lim.norm(dim=1).mean()
    lo, hi = figs.figure("13").facts["vz_gain"]
    assert lo == pytest.approx(1 / float(vz[m].max()), rel=0.02) and hi == pytest.approx(1 / float(vz[m].min()), rel=0.02)
    err = figs.figure("13").facts["uv_error"]
    assert err["offset"] < err["offset_limited"]


def test_fig12_grazing_view_and_zoom_use_simple_parallax(figs):
    p = panels(figs, "12")
    assert {q.scene.parallax.mode for q in p.values()} == {"offset_limited"}
    cams = p["offset_limited"].cameras
    el = math.degrees(math.asin(float(cams.eye[0, 1] / (cams.eye[0] - cams.target[0]).norm())))
    assert el < 15


def test_fig14_discard_removes_exactly_the_pixels_whose_uv_leaves_the_texture(figs):
    p = panels(figs, "14")
    keep, disc = p["keep"].result, p["discard"].result
    assert not p["keep"].scene.parallax.discard and p["discard"].scene.parallax.discard
    inside = ((keep.uv >= 0) & (keep.uv <= 1)).all(1)
    assert torch.equal(disc.mask, keep.mask & inside)
    removed = keep.mask & ~disc.mask
    assert removed.sum() > 0 and int(removed.sum()) == figs.figure("14").facts["discarded"]
    assert torch.all(disc.rgb.permute(0, 2, 3, 1)[removed] == 0)
    kept = disc.mask
    assert torch.equal(disc.rgb.permute(0, 2, 3, 1)[kept], keep.rgb.permute(0, 2, 3, 1)[kept])


def test_fig15_marching_modes_are_closer_to_the_truth_than_offset(figs):
    p = panels(figs, "15")
    assert set(p) == {"steep", "occlusion", "relief", "truth"}
    assert p["truth"].scene.displaced and p["truth"].scene.grid == 300
    assert p["truth"].scene.height_scale == p["relief"].scene.height_scale
    err = figs.figure("15").facts["uv_error"]
    assert err["relief"] < err["offset"] and err["occlusion"] < err["offset"] and err["steep"] < err["offset"]
    assert err["relief"] < 2


def test_study_relief_beats_offset_at_10_degrees_and_all_agree_from_above(figs):
    st = figs.study
    assert st is not None and st.elevations == [10.0, 90.0] and st.presets == ["bricks"]
    assert st.value("uv_mean", "bricks", "relief", 10) < st.value("uv_mean", "bricks", "offset", 10)
    assert st.value("uv_mean", "bricks", "relief", 10) < 1
    for m in MODES:
        assert st.value("uv_mean", "bricks", m, 90) < 1, m
    assert st.value("psnr", "bricks", "relief", 10) > st.value("psnr", "bricks", "offset", 10)
    # the comparison is fair: with the true uv the parallax shading would match the truth to rounding
    assert min(st.psnr_ideal["bricks"]) > 100
    assert all(n > 100 for n in st.pixels["bricks"])
    saved = json.load(open(os.path.join(figs.out_dir, "parallax_error.json")))
    assert saved["uv_mean"]["bricks"]["relief"] == pytest.approx(st.uv_mean["bricks"]["relief"])


def test_study_small_call_answers_the_question_on_stones_too():
    st = parallax_study(elevations=[10, 90], size=64, grid=300, presets=["stones"], texture_size=128)
    assert st.value("uv_mean", "stones", "relief", 10) < st.value("uv_mean", "stones", "offset", 10)
    # the division by v_z: smaller mean error, but a torn error field (the "leaks")
    assert st.value("uv_mean", "stones", "offset", 10) < st.value("uv_mean", "stones", "offset_limited", 10)
    assert st.value("uv_jump", "stones", "offset", 10) > st.value("uv_jump", "stones", "offset_limited", 10)
    for m in MODES:
        assert st.value("uv_mean", "stones", m, 90) < 1


def test_nested_progress_bars_write_no_cursor_codes_into_a_log():
    """`texrelief figures` opens the study's bar inside its own. Written to a file (a CI log),
    tqdm's usual nesting moves the cursor up and back (ESC [ A) around each update: stderr that
    is not a terminal gets each bar on its own line instead, both bars still shown."""
    import contextlib
    import io

    from texrelief._progress import progress_bar
    err = io.StringIO()  # not a terminal: isatty() is False
    with contextlib.redirect_stderr(err):
        outer = progress_bar(total=1, desc="figures", unit="step")
        parallax_study(elevations=[45], size=32, grid=40, presets=["bricks"], texture_size=64,
                       modes=["offset"], progress=True)
        outer.update(1)
        outer.close()
    log = err.getvalue()
    assert "figures" in log and "parallax study" in log and "1/1" in log
    assert "\x1b" not in log, repr(log)


def test_study_rejects_bad_arguments():
    from texrelief import TexreliefError
    with pytest.raises(TexreliefError, match="elevation"):
        parallax_study(elevations=[0])
    with pytest.raises(TexreliefError, match="preset"):
        parallax_study(elevations=[10], presets=["marble"])
    with pytest.raises(TexreliefError, match="mode"):
        parallax_study(elevations=[10], modes=["none"])


def run(*args):
    return subprocess.run([sys.executable, "-m", "texrelief", *args], capture_output=True, text=True, timeout=600)


def test_cli_figures_writes_every_figure(tmp_path):
    out = tmp_path / "figs"
    r = run("figures", "--out", str(out), "--size", "48", "--grid", "200", "--study-size", "40",
            "--elevations", "10,90", "--texture-size", "128", "--quiet", "--threads", "1")
    assert r.returncode == 0, r.stderr
    names = set(os.listdir(out))
    for key in EXPECTED:
        assert f"{key}.png" in names
        assert any(n.startswith(key + ".") and n.endswith(".json") for n in names)
    assert {"parallax_error.png", "parallax_error.json", "index.md"} <= names
    # a panel's scene file re-renders with `texrelief render`
    r2 = run("render", str(out / "fig11_parallax.offset.json"), "--out", str(tmp_path / "re"))
    assert r2.returncode == 0, r2.stderr
    assert iio.imread(tmp_path / "re" / "rgb_0000.png").shape == (48, 48, 3)


@pytest.mark.parametrize("args,msg", [(["--size", "4"], "--size"), (["--elevations", "0,95"], "--elevations"),
                                      (["--elevations", "ten"], "--elevations"), (["--grid", "10"], "--grid"),
                                      (["--threads", "0"], "--threads"), (["--device", "nope"], "--device"),
                                      (["--texture-size", "4"], "--texture-size")])
def test_cli_figures_bad_input_exits_2(tmp_path, capsys, args, msg):
    from texrelief.cli import main
    threads = torch.get_num_threads()
    try:
        rc = main(["figures", "--out", str(tmp_path / "o"), "--quiet", *args])
    finally:
        torch.set_num_threads(threads)
    assert rc == 2 and msg in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_cli_figures_help(capsys):
    from texrelief.cli import main
    with pytest.raises(SystemExit) as e:
        main(["figures", "--help"])
    out = capsys.readouterr().out
    assert e.value.code == 0 and "--out" in out and "index.md" in out
