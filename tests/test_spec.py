"""texrelief.spec: the randomisation spec, its JSON form, its errors, material folders."""
import json

import numpy as np
import pytest

import texrelief.data
import texrelief.spec
from texrelief._checks import SceneError
from texrelief.spec import default_spec, load_spec, spec_from_dict, spec_to_dict


def test_spec_names_are_still_importable_from_data():
    for name in texrelief.spec.__all__:
        assert getattr(texrelief.data, name) is getattr(texrelief.spec, name), name
    assert set(texrelief.spec.__all__) <= set(texrelief.data.__all__)


def test_default_spec_is_both_presets_orbit_views_random_lights():
    s = default_spec()
    assert [m["preset"] for m in s.materials] == ["stones", "bricks"]
    assert s.camera.azimuth == (0.0, 360.0) and s.light.azimuth == (0.0, 360.0)
    assert s.sizes == ((256, 256),)
    assert spec_from_dict(spec_to_dict(s)) == s
    assert spec_from_dict({}) == s  # every key optional


def test_spec_min_layers_reaches_the_rendered_scenes():
    """``parallax.min_layers`` (the adaptive layer count) is kept by the spec, its JSON form and
    the scenes the samples are rendered with; absent, the spec's JSON form has no such key."""
    from texrelief.data import draw, make_scene
    s = spec_from_dict({"parallax": {"mode": "occlusion", "layers": 24, "min_layers": 6}, "grid": 4})
    assert (s.layers, s.min_layers) == (24, 6)
    assert spec_from_dict(json.loads(json.dumps(spec_to_dict(s)))) == s
    par = make_scene(s, draw(s, 0)).parallax
    assert (par.mode, par.layers, par.min_layers) == ("occlusion", 24, 6)
    assert "min_layers" not in spec_to_dict(default_spec())["parallax"] and default_spec().min_layers is None


def test_spec_forms_numbers_ranges_and_choices():
    s = spec_from_dict({"height_scale": 0.15, "normal": ["map", "geometry"], "parallax": {"mode": ["none", "relief"]},
                        "light": {"color": [1, 0.5, 0.25]}, "image": {"sizes": [[32, 24], [16, 16]]}})
    assert s.height_scale == (0.15, 0.15) and s.normal == ("map", "geometry") and s.parallax == ("none", "relief")
    assert s.light.color == ((1.0, 0.5, 0.25), (1.0, 0.5, 0.25)) and s.sizes == ((32, 24), (16, 16))
    assert spec_from_dict(json.loads(json.dumps(spec_to_dict(s)))) == s


@pytest.mark.parametrize("d, match", [
    ({"cameras": []}, r"unknown key 'cameras'"),
    ({"camera": {"elevation": [10, 95]}}, r"camera\.elevation\[1\]: expected a value in \[-90, 90\], got 95"),
    ({"camera": {"distance": [3, 2]}}, r"camera\.distance: low 3 is above high 2"),
    ({"camera": {"fov_y": [0, 40]}}, r"camera\.fov_y\[0\]: expected a value in \(0"),
    ({"camera": {"azimuth": [0, 1, 2]}}, r"camera\.azimuth: expected a number or a range \[low, high\]"),
    ({"light": {"color": [[1, 1, 1], [0.5, 1, 1]]}}, r"light\.color: low .* is above high"),
    ({"light": {"color": [-1, 1, 1]}}, r"light\.color: colour components must be >= 0"),
    ({"light": {"spin": 1}}, r"unknown key 'light\.spin'"),
    ({"materials": []}, r"materials: expected a non-empty list"),
    ({"materials": [{"preset": "wood"}]}, r"materials\[0\]\.preset: expected one of stones, bricks, got 'wood'"),
    ({"materials": [{"preset": "stones", "albedo": "a.png"}]}, r"materials\[0\]: expected exactly one of"),
    ({"materials": [{"albedo": "nope.png"}]}, r"materials\[0\]\.albedo: .*nope\.png: no such file"),
    ({"materials": [{"folder": "nope"}]}, r"materials\[0\]\.folder: .*nope: no such folder"),
    ({"parallax": {"mode": ["none", "wobble"]}}, r"parallax\.mode\[1\]: expected one of none, offset"),
    ({"parallax": {"layers": 0}}, r"parallax\.layers: expected an integer in \[1, 4096\]"),
    ({"parallax": {"layers": 16, "min_layers": 17}}, r"parallax\.min_layers: expected an integer in \[1, 16\]"),
    ({"parallax": {"min_layers": 2.5}}, r"parallax\.min_layers: expected an integer"),
    ({"phong": {"ka": -1}}, r"phong\.ka: expected a value in \[0"),
    ({"height_scale": [0.1, "x"]}, r"height_scale\[1\]: expected a number, got str"),
    ({"image": {"sizes": [[32, 24]], "width": 8}}, r"image\.sizes: give either"),
    ({"image": {"width": 0}}, r"image\.width: expected an integer in \[1"),
    ({"seed": -1}, r"seed: expected an integer in \[0"),
])
def test_bad_specs_name_the_key(tmp_path, d, match):
    with pytest.raises(SceneError, match=match):
        spec_from_dict(d, base_dir=str(tmp_path))


def test_spec_file_errors_name_the_file(tmp_path):
    p = tmp_path / "spec.json"
    p.write_text('{"camera": {"jitter": -1}}')
    with pytest.raises(SceneError, match=r"spec\.json: camera\.jitter: expected a value in \[0"):
        load_spec(p)
    p.write_text('{"camera": ')
    with pytest.raises(SceneError, match=r"spec\.json: not valid JSON"):
        load_spec(p)
    with pytest.raises(SceneError, match=r"missing\.json: no such spec file"):
        load_spec(tmp_path / "missing.json")


def _png(path, shape=(4, 4, 3)):
    import imageio.v3 as iio
    iio.imwrite(path, np.full(shape, 128, np.uint8))


def test_material_folders_and_folders_of_folders(tmp_path):
    rock = tmp_path / "rock"
    rock.mkdir()
    for f in ("Rock_Color.png", "Rock_Displacement.png", "Rock_NormalDX.png", "Rock_Roughness.png", "notes.txt"):
        _png(rock / f) if f.endswith(".png") else (rock / f).write_text("x")
    lib = tmp_path / "lib"
    for sub in ("b", "a"):
        (lib / sub).mkdir(parents=True)
        _png(lib / sub / "albedo.png")
        _png(lib / sub / "height.png", (4, 4))
        _png(lib / sub / "normal_gl.png")
        _png(lib / sub / "normal_dx.png")
    (tmp_path / "spec.json").write_text(json.dumps({"materials": [{"folder": "rock"}, {"folder": "lib"},
                                                                  {"albedo": "rock/Rock_Color.png", "name": "c"}]}))
    s = load_spec(tmp_path / "spec.json")
    names = [m["name"] for m in s.materials]
    assert names == ["rock", "lib/a", "lib/b", "c"]
    assert s.materials[0]["albedo"] == str(rock / "Rock_Color.png")
    assert s.materials[0]["height"] == str(rock / "Rock_Displacement.png")
    assert s.materials[0]["flip_green"] is True  # only a DirectX normal map
    assert "ao" not in s.materials[0]
    assert s.materials[1]["normal"] == str(lib / "a" / "normal_gl.png") and s.materials[1]["flip_green"] is False
    (tmp_path / "empty").mkdir()
    with pytest.raises(SceneError, match=r"materials\[0\]\.folder: .*empty: holds no maps"):
        spec_from_dict({"materials": [{"folder": "empty"}]}, base_dir=str(tmp_path))
    _png(rock / "rock_albedo.png")
    with pytest.raises(SceneError, match=r"both Rock_Color\.png and rock_albedo\.png look like the albedo map"):
        spec_from_dict({"materials": [{"folder": "rock"}]}, base_dir=str(tmp_path))
