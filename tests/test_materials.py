"""Map loading (SCENE.md "Images and maps"): bit depths, channels, sizes, neutral maps, bad files."""
import numpy as np
import pytest
import torch

import imageio.v3 as iio
from texrelief import MapError, Material, read_image
from texrelief.materials import stack


def write16(path, arr):
    import cv2
    iio.imwrite(path, arr, plugin="opencv")  # imageio's opencv plugin writes 16-bit colour PNGs exactly
    assert cv2.imread(str(path), cv2.IMREAD_UNCHANGED).dtype == np.uint16


@pytest.mark.parametrize("channels", [1, 3, 4])
def test_16_bit_pngs_keep_16_bits(tmp_path, channels):
    g = np.random.default_rng(0)
    shape = (7, 5) if channels == 1 else (7, 5, channels)
    a = g.integers(0, 65536, size=shape, dtype=np.uint16)
    write16(tmp_path / "m.png", a)
    got = read_image(tmp_path / "m.png")
    want = (a.astype(np.float64) / 65535).reshape(7, 5, -1)
    # exact up to float32 rounding: far below the 1/255 ~ 4e-3 an 8-bit cut would cost
    assert got.shape == want.shape and np.abs(got - want).max() < 1e-7


def test_8_bit_gray_rgb_rgba(tmp_path):
    g = np.random.default_rng(1)
    rgb = g.integers(0, 256, size=(4, 6, 3), dtype=np.uint8)
    iio.imwrite(tmp_path / "rgb.png", rgb)
    iio.imwrite(tmp_path / "rgba.png", np.concatenate([rgb, np.full((4, 6, 1), 7, np.uint8)], -1))
    iio.imwrite(tmp_path / "gray.png", rgb[..., 0])
    assert np.allclose(read_image(tmp_path / "rgb.png"), rgb / 255.0, atol=1e-7)
    m = Material.load(albedo=tmp_path / "rgba.png", height=tmp_path / "rgb.png", ao=tmp_path / "gray.png")
    assert m.albedo.shape == (1, 3, 4, 6)  # alpha ignored
    assert torch.allclose(m.albedo[0], torch.from_numpy(rgb / 255.0).permute(2, 0, 1).float(), atol=1e-7)
    assert torch.allclose(m.height[0, 0], torch.from_numpy(rgb[..., 0] / 255.0).float(), atol=1e-7)  # first channel
    g2 = Material.load(albedo=tmp_path / "gray.png")
    assert torch.equal(g2.albedo[0, 0], g2.albedo[0, 2])  # gray broadcast to RGB


def test_jpeg_and_maps_of_different_sizes(tmp_path):
    iio.imwrite(tmp_path / "a.jpg", np.full((9, 13, 3), 128, np.uint8))
    iio.imwrite(tmp_path / "h.png", np.zeros((3, 17), np.uint8))
    m = Material.load(albedo=tmp_path / "a.jpg", height=tmp_path / "h.png")
    assert m.albedo.shape == (1, 3, 9, 13) and m.height.shape == (1, 1, 3, 17)
    assert abs(float(m.albedo.mean()) - 128 / 255) < 2 / 255  # JPEG is lossy but flat colour survives
    assert m.normal.shape == (1, 3, 1, 1) and m.given == ("albedo", "height")


def test_neutral_values():
    m = Material.neutral()
    assert m.albedo.flatten().tolist() == [1, 1, 1] and m.height.item() == 0 and m.ao.item() == 1
    assert m.tangent_normals().flatten().tolist() == [0, 0, 1]


@pytest.mark.parametrize("content,msg", [(b"", "empty file"), (b"\x89PNG\r\n\x1a\n" + b"\0" * 30, "corrupt"),
                                         (b"GIF89a garbage", "cannot decode"), (b"\xff\xd8\xff\xe0 truncated jpeg", "cannot decode")])
def test_bad_files_name_the_file(tmp_path, content, msg):
    p = tmp_path / "bad.png"
    p.write_bytes(content)
    with pytest.raises(MapError, match=rf"bad.png: .*{msg}"):
        read_image(p)


def test_missing_file_and_folder(tmp_path):
    with pytest.raises(MapError, match="nope.png: no such file"):
        Material.load(albedo=tmp_path / "nope.png")
    with pytest.raises(MapError, match="is a folder"):
        read_image(tmp_path)


def test_stack_batches_materials_and_checks_counts():
    a = Material.from_tensors(albedo=torch.zeros(3, 4, 4))
    b = Material.from_tensors(albedo=torch.ones(3, 4, 4))
    s = stack([a, b])
    assert s.batch_size == 2 and torch.equal(s.albedo[1], torch.ones(3, 4, 4))
    from texrelief import TexreliefError
    with pytest.raises(TexreliefError, match="expected 1 or the same count"):
        Material(albedo=torch.zeros(2, 3, 1, 1), height=torch.zeros(3, 1, 1, 1), normal=torch.zeros(1, 3, 1, 1),
                 ao=torch.ones(1, 1, 1, 1))


def test_derive_normal_and_ao_from_the_height_map(tmp_path):
    import json
    from texrelief import SceneError, load_scene
    from texrelief.maps import ao_from_height, normal_from_height
    h = (np.random.default_rng(3).random((16, 16)) * 255).astype(np.uint8)
    iio.imwrite(tmp_path / "h.png", h)
    (tmp_path / "s.json").write_text(json.dumps({"material": {"height": "h.png", "derive": ["normal", "ao"]},
                                                 "height_scale": 0.1}))
    scene, _ = load_scene(tmp_path / "s.json")
    m = scene.material
    assert m.normal.shape == (1, 3, 16, 16) and m.ao.shape == (1, 1, 16, 16)
    assert torch.allclose(m.normal, normal_from_height(m.height, 0.1))
    assert torch.allclose(m.ao, ao_from_height(m.height, 0.1))
    assert {"normal", "ao"} <= set(m.given)
    (tmp_path / "b.json").write_text(json.dumps({"material": {"height": "h.png", "derive": ["albedo"]}}))
    with pytest.raises(SceneError, match="material.derive"):
        load_scene(tmp_path / "b.json")


def test_integer_tensors_scale_as_their_files_do_and_others_are_refused(tmp_path):
    """from_tensors of a decoded image (uint8, uint16 arrays, channels first) gives the maps
    Material.load gives of the file; integer types with no image scale, bool and paths are refused."""
    from texrelief import TexreliefError
    g = np.random.default_rng(3)
    rgb8 = g.integers(0, 256, size=(5, 7, 3), dtype=np.uint8)
    rgb16 = g.integers(0, 65536, size=(5, 7, 3), dtype=np.uint16)
    iio.imwrite(tmp_path / "a8.png", rgb8)
    write16(tmp_path / "a16.png", rgb16)
    for arr, path in ((rgb8, "a8.png"), (rgb16, "a16.png")):
        want = Material.load(albedo=tmp_path / path, height=tmp_path / path)
        chw = np.ascontiguousarray(arr.transpose(2, 0, 1))
        got = Material.from_tensors(albedo=chw, height=chw)
        assert torch.equal(got.albedo, want.albedo) and torch.equal(got.height, want.height), path
        assert float(got.albedo.max()) <= 1.0 and float(got.albedo.max()) > 0.9
    assert torch.equal(Material.from_tensors(ao=torch.from_numpy(rgb8[..., 0])).ao[0, 0],
                       torch.from_numpy(rgb8[..., 0]).float() / 255)
    for bad, msg in ((torch.randint(0, 255, (3, 4, 4)), "a map of torch.int64 has no known scale"),
                     (torch.ones(4, 4, dtype=torch.bool), "a map of torch.bool has no known scale"),
                     ("albedo.png", "expected a tensor or array, got the path 'albedo.png'"),
                     (object(), "expected a tensor or array, got object")):
        with pytest.raises(TexreliefError, match=r"Material\.albedo: " + msg):
            Material.from_tensors(albedo=bad)
