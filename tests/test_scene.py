"""Scene files: defaults from SCENE.md and one clear error per bad input."""
import json

import pytest
import torch

from texrelief import SceneError, TexreliefError, load_scene, scene_from_dict
from texrelief.scene import scene_to_dict


def test_defaults_are_the_pages():
    scene, cams = scene_from_dict({})
    assert (scene.grid, scene.height_scale, scene.normal, scene.ao) == (100, 0.2, "map", True)
    assert scene.displaced and scene.parallax.mode == "none" and scene.parallax.layers == 32
    assert scene.parallax.discard is True
    assert scene.lights[0].position == (0, 2, 0) and scene.lights[0].color == (1, 1, 1)
    p = scene.phong
    assert (p.ka, p.kd, p.ks, p.shininess) == (0.2, 0.8, 0.6, 256)
    assert (cams.width, cams.height) == (256, 256) and scene.background == (0, 0, 0)
    assert cams.eye[0].tolist() == [0, 1.5, 2.0] and float(cams.fov_y[0]) == 45
    assert cams.up[0].tolist() == [0, 1, 0]


def test_every_camera_key_is_optional():
    _, cams = scene_from_dict({"cameras": [{}, {"fov_y": 30}]})
    assert cams.eye.tolist() == [[0, 1.5, 2.0], [0, 1.5, 2.0]] and cams.fov_y.tolist() == [45, 30]


def test_round_trip_through_scene_to_dict():
    d = {"grid": 7, "height_scale": 0.1, "normal": "geometry", "ao": False,
         "parallax": {"mode": "none", "layers": 5, "discard": False}, "light": {"position": [1, 2, 3], "color": [1, 0.5, 0]},
         "phong": {"ka": 0.1, "kd": 0.5, "ks": 0.2, "shininess": 16},
         "cameras": [{"eye": [0, 1, 2], "target": [0, 0, 0], "up": [0, 1, 0], "fov_y": 30}],
         "image": {"width": 20, "height": 10, "background": [0.1, 0.2, 0.3]}}
    scene, cams = scene_from_dict(d)
    d2 = scene_to_dict(scene, cams)
    scene2, cams2 = scene_from_dict(d2)
    for f in ("grid", "height_scale", "normal", "ao", "parallax", "lights", "phong", "background", "displaced"):
        assert getattr(scene2, f) == getattr(scene, f), f
    assert torch.equal(cams2.eye, cams.eye) and cams2.width == 20


BAD = [
    ({"gird": 3}, r"unknown key 'gird'"),
    ({"parallax": {"mode": "fancy"}}, r"parallax.mode: expected one of none, offset"),
    ({"parallax": {"mdoe": "offset"}}, r"unknown key 'parallax.mdoe'"),
    ({"normal": "bump"}, r"normal: expected one of flat, geometry, map"),
    ({"grid": 0}, r"grid: expected an integer in \[1"),
    ({"grid": "100"}, r"grid: expected an integer, got str"),
    ({"grid": True}, r"grid: expected an integer, got bool"),
    ({"height_scale": "big"}, r"height_scale: expected a number"),
    ({"ao": 1}, r"ao: expected true or false"),
    ({"cameras": [{"eye": [0, 1, 2], "fov_y": 0}]}, r"cameras\[0\].fov_y: expected a value in \(0"),
    ({"cameras": [{"eye": [0, 1, 2], "fov_y": 180}]}, r"cameras\[0\].fov_y"),
    ({"cameras": [{"eye": [0, 1, 2]}, {"eye": [1, 1, 1], "target": [1, 1, 1]}]}, r"cameras\[1\]: eye .* equals target"),
    ({"cameras": [{"eye": [0, 2, 0], "up": [0, 1, 0]}]}, r"cameras\[0\].up: .* parallel"),
    ({"cameras": [{"eye": [0, 1]}]}, r"cameras\[0\].eye: expected a list of 3 numbers"),
    ({"cameras": []}, r"cameras: expected a non-empty list"),
    ({"image": {"width": 0}}, r"image.width: expected an integer in \[1"),
    ({"image": {"height": 0}}, r"image.height"),
    ({"image": {"background": [0, 0]}}, r"image.background: expected a list of 3"),
    ({"light": {"position": [0, float("nan"), 0]}}, r"light.position\[1\]: expected a finite number"),
    ({"phong": {"shininess": float("inf")}}, r"phong.shininess: expected a finite number"),
    ({"phong": {"ka": -1}}, r"phong.ka: expected a value in \[0"),
    ({"displace": True, "parallax": {"mode": "offset"}}, r"displace: true cannot be combined"),
    ({"material": {"preset": "marble"}}, r"material.preset: expected one of stones, bricks"),
    ({"material": {"albedo": 3}}, r"material.albedo: expected an image file path"),
    ({"parallax": {"layers": 0}}, r"parallax.layers"),
    ([1, 2], r"expected an object"),
]


@pytest.mark.parametrize("d,msg", BAD, ids=[m for _, m in BAD])
def test_bad_scene_dicts_name_the_key(d, msg):
    with pytest.raises(SceneError, match=msg):
        scene_from_dict(d)


def test_missing_image_names_the_file(tmp_path):
    p = tmp_path / "s.json"
    p.write_text(json.dumps({"material": {"albedo": "nope.png"}}))
    with pytest.raises(TexreliefError, match=r"nope.png: no such file"):
        load_scene(p)


def test_not_json_names_the_file_and_position(tmp_path):
    p = tmp_path / "s.json"
    p.write_text('{"grid": 3,,}')
    with pytest.raises(SceneError, match=r"s.json: not valid JSON .* line 1, column 12"):
        load_scene(p)
    p.write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(SceneError, match=r"not a JSON scene file"):
        load_scene(p)
    p.write_text('{"grid": NaN}')
    with pytest.raises(SceneError, match=r"s.json: grid: expected an integer, got float nan"):
        load_scene(p)
    with pytest.raises(SceneError, match=r"no such scene file"):
        load_scene(tmp_path / "missing.json")


def test_paths_are_relative_to_the_scene_file(tmp_path):
    import numpy as np
    import imageio.v3 as iio
    sub = tmp_path / "maps"
    sub.mkdir()
    iio.imwrite(sub / "a.png", (np.arange(12, dtype=np.uint8).reshape(3, 4) * 20))
    (tmp_path / "s.json").write_text(json.dumps({"material": {"albedo": "maps/a.png"}}))
    scene, _ = load_scene(tmp_path / "s.json")
    assert scene.material.albedo.shape == (1, 3, 3, 4)
    assert abs(float(scene.material.albedo[0, 0, 0, 1]) - 20 / 255) < 1e-7
