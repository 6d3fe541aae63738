"""texrelief.data: per-sample parameters, labels, datasets and tar members (the spec: test_spec.py)."""
import json
import math

import pytest
import torch

from texrelief import render, scene_from_dict
from texrelief.data import (RenderDataset, RenderIterableDataset, collate, decode_sample, default_spec, draw,
                            encode_sample, render_samples, sample_seed, spec_from_dict, spec_to_dict)
from texrelief.output import to_uint8

BUFFERS = ("rgb", "mask", "depth", "normal", "uv", "position")


def tiny(**over):
    """A spec that renders in milliseconds; both presets at a small size."""
    d = {"materials": [{"preset": "stones", "size": 16}, {"preset": "bricks", "size": 16}], "grid": 6,
         "image": {"width": 20, "height": 16}}
    d.update(over)
    return spec_from_dict(d)


# ----------------------------------------------------------------------------- parameters

def test_each_sample_depends_on_seed_and_index_only():
    s = tiny(camera={"elevation": [10, 80]}, height_scale=[0.05, 0.3], normal=["map", "flat"],
             image={"sizes": [[20, 16], [8, 8]]})
    later = [draw(s, i) for i in (7, 3, 0)]
    assert [draw(s, i) for i in (0, 3, 7)] == later[::-1]
    assert draw(s, 3) != draw(s, 4)
    assert draw(spec_from_dict({**spec_to_dict(s), "seed": 1}), 3) != draw(s, 3)
    # pinned: a change here changes every dataset ever generated (blake2b of (seed, index), then torch's CPU
    # Mersenne Twister in float64)
    assert sample_seed(0, 3) == 179640506148643295
    assert draw(default_spec(), 0).azimuth == 132.87615913569604
    ps = [draw(s, i) for i in range(200)]
    assert {p.material for p in ps} == {0, 1} and {p.normal for p in ps} == {"map", "flat"}
    assert {(p.width, p.height) for p in ps} == {(20, 16), (8, 8)}
    for p in ps:
        assert 10 <= p.elevation <= 80 and 0.05 <= p.height_scale <= 0.3 and 0 <= p.azimuth <= 360
        assert abs(p.target[0]) <= 0.2 and abs(p.target[2]) <= 0.2 and p.target[1] == 0
        assert math.isclose(math.dist(p.light_position, (0, 0, 0)), p.light_distance, rel_tol=1e-12)
        assert all(0.7 <= c <= 1 for c in p.light_color)


def test_fixed_ranges_give_their_value():
    s = tiny(camera={"azimuth": 30, "elevation": 90, "distance": 2, "fov_y": 40, "jitter": 0},
             light={"azimuth": 0, "elevation": 90, "distance": 2, "color": [1, 1, 1]}, height_scale=0.2)
    p = draw(s, 5)
    assert (p.azimuth, p.elevation, p.distance, p.fov_y, p.height_scale) == (30, 90, 2, 40, 0.2)
    assert p.target == (0.0, 0.0, 0.0) and p.light_color == (1, 1, 1)
    (smp,) = render_samples(s, [5])  # straight above: spherical() picks the up vector
    assert smp["mask"].any()


# ----------------------------------------------------------------------------- labels

def test_sample_has_every_label_with_its_shape(device):
    s = tiny()
    smp = render_samples(s, [0], device)[0]
    shapes = {"rgb": (3, 16, 20), "mask": (16, 20), "depth": (16, 20), "normal": (3, 16, 20), "uv": (2, 16, 20),
              "position": (3, 16, 20), "K": (3, 3), "extrinsics": (3, 4), "light_position": (3,), "light_color": (3,)}
    for k, shape in shapes.items():
        assert tuple(smp[k].shape) == shape, k
        assert smp[k].device.type == torch.device(device).type
    assert smp["mask"].dtype == torch.bool and smp["rgb"].dtype == torch.float32
    assert smp["key"] == "000000000" and smp["index"] == 0 and smp["material"] in ("stones", "bricks")
    p = smp["params"]
    for k in ("seed", "material", "normal", "height_scale", "parallax", "image", "camera", "light", "K", "extrinsics",
              "scene"):
        assert k in p, k
    assert json.loads(json.dumps(p)) == p  # plain JSON
    assert torch.equal(torch.tensor(p["K"]), smp["K"].cpu())


def test_intrinsics_extrinsics_and_depth_agree_with_the_buffers():
    """Project each drawn world point with K [R | t]: it lands on its pixel centre at its depth."""
    s = tiny(image={"width": 24, "height": 18})
    for smp in render_samples(s, [1, 2]):
        m = smp["mask"]
        assert m.sum() > 50
        pts = smp["position"].permute(1, 2, 0)[m].double()           # (P, 3) world
        cam = pts @ smp["extrinsics"][:, :3].double().T + smp["extrinsics"][:, 3].double()
        pix = cam @ smp["K"].double().T
        r, c = torch.nonzero(m, as_tuple=True)
        # float32 buffers and matrices: a few 1e-4 of a pixel / of a world unit
        assert torch.allclose(pix[:, 0] / pix[:, 2], c.double(), atol=5e-3)
        assert torch.allclose(pix[:, 1] / pix[:, 2], r.double(), atol=5e-3)
        assert torch.allclose(cam[:, 2], smp["depth"][m].double(), atol=1e-4)
        assert torch.allclose(smp["normal"].norm(dim=0)[m], torch.ones(()), atol=1e-5)


def test_the_scene_in_the_params_renders_the_same_image():
    s = tiny(parallax={"mode": "offset"})
    smp = render_samples(s, [3])[0]
    scene, cams = scene_from_dict(smp["params"]["scene"])
    res = render(scene, cams)
    assert torch.equal(res.rgb[0], smp["rgb"]) and torch.equal(res.depth[0], smp["depth"])


def test_samples_sharing_a_scene_render_together_as_they_do_alone():
    s = tiny(materials=[{"preset": "bricks", "size": 16}], height_scale=0.2,
             light={"azimuth": 10, "elevation": 60, "distance": 2, "color": [1, 1, 1]})
    together = render_samples(s, range(4), batch_size=4)
    for i, smp in enumerate(together):
        alone = render_samples(s, [i])[0]
        for k in BUFFERS:
            # the same arithmetic per view; batched matmuls may round differently in the last bit
            assert torch.allclose(smp[k].float(), alone[k].float(), atol=1e-5), k


def test_samples_sharing_a_scene_render_in_one_call_by_default(monkeypatch):
    """Batching pays on the CPU too (16 views of one scene in one call ~0.76x the time of 16 calls,
    one thread): by default the samples of a shared scene go to render() together; with
    batch_size the calls are as given; samples of different scenes are never mixed."""
    import texrelief.data as D
    calls = []
    real = D.render

    def spy(scene, cams, batch_size=None, **kw):
        calls.append((len(cams), batch_size))
        return real(scene, cams, batch_size=batch_size, **kw)
    monkeypatch.setattr(D, "render", spy)
    shared = tiny(materials=[{"preset": "bricks", "size": 16}], height_scale=0.2,
                  light={"azimuth": 10, "elevation": 60, "distance": 2, "color": [1, 1, 1]})
    assert len(render_samples(shared, range(5))) == 5 and calls == [(5, None)]
    calls.clear()
    render_samples(shared, range(5), batch_size=2)
    assert calls == [(5, 2)]
    calls.clear()
    # a height scale drawn per sample, which parallax reads: the marches take each view's
    per_view = tiny(materials=[{"preset": "bricks", "size": 16}], height_scale=[0.1, 0.3], parallax={"mode": "offset"})
    render_samples(per_view, range(3))
    assert [n for n, _ in calls] == [3]


@pytest.mark.parametrize("parallax", [None, {"mode": "occlusion", "layers": 8}], ids=["displaced", "occlusion"])
def test_samples_of_their_own_light_and_height_render_together_by_material_in_request_order(monkeypatch, parallax):
    """Samples that differ only in their light and height scale (both drawn per sample by default)
    render in one call, each view with its own (view_lights, view_height_scales), grouped by
    material wherever they are in the request; the list keeps the request's order, and each
    sample is the one rendered alone, bit for bit (a height scale of 0 among them too), displaced
    or with parallax (flat, the marches reading each view's scale)."""
    import texrelief.data as D
    calls = []
    real = D.render

    def spy(scene, cams, **kw):
        calls.append((scene.material.name, len(cams), len(kw["view_lights"]), len(kw["view_height_scales"])))
        return real(scene, cams, **kw)
    s = tiny(height_scale=[0.0, 0.4], **({"parallax": parallax} if parallax else {}))  # two materials; lights
    # and height scales drawn per sample
    order = [7, 2, 5, 0, 3, 6, 1, 4]
    with monkeypatch.context() as m:
        m.setattr(D, "render", spy)
        got = render_samples(s, order)
    mats = [D.draw(s, i).material for i in order]
    names = [s.materials[k]["name"] for k in mats]
    assert len({D.draw(s, i).light_position for i in order}) == 8 and len(set(names)) == 2
    assert len({D.draw(s, i).height_scale for i in order}) == 8
    assert sorted(calls) == sorted((n,) + (names.count(n),) * 3 for n in set(names))  # a call a material
    assert [smp["index"] for smp in got] == order
    for i, smp in zip(order, got):
        alone = render_samples(s, [i])[0]
        assert smp["params"] == alone["params"]  # (its own light in its record)
        for k in BUFFERS:
            assert torch.equal(smp[k], alone[k]), (i, k)


# ----------------------------------------------------------------------------- datasets

def test_map_dataset_items_and_batches():
    s = tiny()
    ds = RenderDataset(s, length=3, start=10)
    assert len(ds) == 3 and ds[0]["index"] == 10 and ds[-1]["index"] == 12
    with pytest.raises(IndexError):
        ds[3]
    items = ds.__getitems__([2, 0])
    assert [x["index"] for x in items] == [12, 10]
    assert torch.equal(items[1]["rgb"], ds[0]["rgb"])
    b = collate(items)
    assert b["rgb"].shape == (2, 3, 16, 20) and b["index"].tolist() == [12, 10] and len(b["params"]) == 2


@pytest.mark.parametrize("context", [None, "forkserver", "spawn"], ids=["fork", "forkserver", "spawn"])
def test_dataloader_with_two_workers_yields_each_index_once(context):
    """Each index comes once, and each sample is the one the dataset renders in this process, with
    workers forked (Linux's default up to Python 3.13) or started by forkserver (Python 3.14's) or
    spawn (macOS's and Windows'), which get the datasets pickled, not inherited."""
    s = tiny(image={"width": 8, "height": 8}, grid=2)
    ds = RenderDataset(s, length=7)
    dl = torch.utils.data.DataLoader(ds, batch_size=2, num_workers=2, collate_fn=collate, shuffle=True,
                                     generator=torch.Generator().manual_seed(0), multiprocessing_context=context)
    seen = {}
    for b in dl:
        for i, rgb in zip(b["index"].tolist(), b["rgb"]):
            seen.setdefault(i, []).append(rgb)
    assert sorted(seen) == list(range(7)) and all(len(v) == 1 for v in seen.values())
    for i in (0, 4):
        assert torch.equal(seen[i][0], ds[i]["rgb"])
    it = RenderIterableDataset(s, count=9, chunk=2)
    dl = torch.utils.data.DataLoader(it, batch_size=3, num_workers=2, collate_fn=collate, multiprocessing_context=context)
    got = {}
    for b in dl:
        for i, rgb in zip(b["index"].tolist(), b["rgb"]):
            assert i not in got
            got[i] = rgb
    assert sorted(got) == list(range(9))
    assert torch.equal(got[5], ds[5]["rgb"])  # the same sample whichever dataset or worker renders it


@pytest.mark.parametrize("count, chunk, world", [(9, 2, 2), (10, 3, 3), (1, 4, 2), (12, 1, 5), (0, 2, 2)])
def test_iterable_ranks_split_without_overlap_and_length_is_right(count, chunk, world):
    s = tiny(image={"width": 2, "height": 2}, grid=1, materials=[{"preset": "stones", "size": 8}])
    seen = []
    for rank in range(world):
        ds = RenderIterableDataset(s, count=count, start=100, chunk=chunk, rank=rank, world_size=world)
        idx = [x["index"] for x in ds]
        assert len(idx) == len(ds)
        seen += idx
    assert sorted(seen) == list(range(100, 100 + count))


def test_endless_iterable_dataset():
    s = tiny(image={"width": 2, "height": 2}, grid=1)
    it = iter(RenderIterableDataset(s))
    assert [next(it)["index"] for _ in range(3)] == [0, 1, 2]
    with pytest.raises(TypeError, match="endless"):
        len(RenderIterableDataset(s))


# ----------------------------------------------------------------------------- tar members

def test_encode_decode_round_trip_and_same_bytes():
    s = tiny()
    smp = render_samples(s, [4])[0]
    raw = encode_sample(smp)
    assert raw["__key__"] == "000000004" and set(raw) == {"__key__", "png", "npz", "json"}
    assert encode_sample(render_samples(s, [4])[0]) == raw  # no timestamps anywhere
    back = decode_sample(raw)
    assert set(back) == set(smp)
    assert torch.equal(back["rgb"], torch.from_numpy(to_uint8(smp["rgb"].numpy())).float() / 255)
    for k in ("mask", "depth", "normal", "uv", "position", "K", "extrinsics", "light_position", "light_color"):
        assert back[k].dtype == smp[k].dtype and torch.equal(back[k], smp[k]), k
    assert back["params"] == smp["params"]
    stored = encode_sample(smp, compress=False)
    assert len(stored["npz"]) > len(raw["npz"]) and torch.equal(decode_sample(stored)["depth"], smp["depth"])


def _npy_members(seed=0):
    import io

    import numpy as np
    rng = np.random.default_rng(seed)
    arrays = {"mask.npy": rng.random((13, 17)) > 0.5, "depth.npy": rng.random((13, 17)).astype(np.float32),
              "normal.npy": rng.standard_normal((13, 17, 3)).astype(np.float32), "K.npy": np.eye(3, dtype=np.float32),
              "empty.npy": np.zeros((0, 4), np.float32)}
    members = []
    for name, a in arrays.items():
        b = io.BytesIO()
        np.lib.format.write_array(b, a, allow_pickle=False)
        members.append((name, b.getvalue()))
    return arrays, members


def test_npz_members_are_laid_out_as_zipfile_writes_them_and_load_back():
    """texrelief._npz lays out the samples' zip itself (zipfile cannot take data deflated elsewhere):
    deflated by the standard library's zlib or stored, its bytes are zipfile's (writestr of a
    ZipInfo of that name and date), and deflated by ISA-L it is a zip that zipfile checks (CRCs)
    and np.load reads back; past zip's 32-bit sizes it is zipfile's own (zip64) file."""
    import io
    import zipfile
    import zlib

    import numpy as np

    from texrelief import _npz
    arrays, members = _npy_members()
    date = (1980, 1, 1, 0, 0, 0)
    for compress in (False, True):
        ref = io.BytesIO()
        with zipfile.ZipFile(ref, "w") as z:
            for name, data in members:
                z.writestr(zipfile.ZipInfo(name, date), data, compress_type=zipfile.ZIP_DEFLATED if compress
                           else zipfile.ZIP_STORED, compresslevel=1 if compress else None)
        if zipfile.ZipInfo(members[0][0]).create_system == 3:  # (zipfile on Windows writes 0)
            assert _npz.npz_bytes(members, compress, date, deflate=zlib) == ref.getvalue(), compress
        got = _npz.npz_bytes(members, compress, date)  # (ISA-L where deflated)
        with zipfile.ZipFile(io.BytesIO(got)) as z:
            assert z.testzip() is None
            assert [(i.filename, i.compress_type, i.date_time, i.file_size) for i in z.infolist()] == \
                [(n, 8 if compress else 0, date, len(d)) for n, d in members]
        loaded = np.load(io.BytesIO(got))
        for name, a in arrays.items():
            b = loaded[name[:-4]]
            assert b.dtype == a.dtype and b.shape == a.shape and np.array_equal(b, a), name
    deflated, stored = (len(_npz.npz_bytes(members, c)) for c in (True, False))
    assert deflated < 0.9 * stored
    old = _npz._LIMIT
    try:  # (a limit of 100 bytes: the members need zip64 records, left to zipfile)
        _npz._LIMIT = 100
        big = _npz.npz_bytes(members, True, date)
    finally:
        _npz._LIMIT = old
    assert big == _npz._by_zipfile(members, True, date) and np.array_equal(np.load(io.BytesIO(big))["depth"],
                                                                          arrays["depth.npy"])


def test_a_deflated_npz_without_isal_names_the_package_and_the_extra(monkeypatch):
    import builtins

    from texrelief import TexreliefError
    from texrelief._npz import npz_bytes
    real = builtins.__import__

    def no_isal(name, *a, **kw):
        if name == "isal" or name.startswith("isal."):
            raise ImportError(name)
        return real(name, *a, **kw)
    monkeypatch.setattr(builtins, "__import__", no_isal)
    members = _npy_members()[1]
    with pytest.raises(TexreliefError, match=r"isal package .*pip install 'texrelief\[data\]'.*--uncompressed"):
        npz_bytes(members, True)
    assert npz_bytes(members, False)  # (stored: no isal needed)


def test_datasets_check_their_arguments_when_built_and_indices_are_integers():
    import numpy as np
    from texrelief import TexreliefError
    from texrelief.bench import run_bench
    spec = {"grid": 4, "image": {"width": 8, "height": 8}}
    for cls in (RenderDataset, RenderIterableDataset):
        name = cls.__name__
        with pytest.raises(TexreliefError, match=rf"{name}\(\): device 'gpu0' is not usable here"):
            cls(spec, device="gpu0")
        if not torch.cuda.is_available():
            with pytest.raises(TexreliefError, match=rf"{name}\(\): device 'cuda' is not usable here"):
                cls(spec, device="cuda")
        for bad in (0, -2, 1.5, True):
            with pytest.raises(TexreliefError, match=rf"{name}\(\): batch_size: expected an integer"):
                cls(spec, batch_size=bad)
    ds = RenderDataset(spec, length=3)
    for bad in (1.5, "1", True, None):
        with pytest.raises(TypeError, match="RenderDataset: an index must be an integer"):
            ds[bad]
    a = ds[2]
    for same in (np.int64(2), torch.tensor(2), -1):  # numpy and 0-d torch integers, negative from the end
        assert torch.equal(ds[same]["rgb"], a["rgb"])
    with pytest.raises(TexreliefError, match=r"collate\(\): no samples"):
        collate([])
    for kw, msg in (({"rounds": 0}, "--rounds: expected a positive number, got 0"),
                    ({"threads": 0}, "--threads: expected a positive number, got 0"),
                    ({"cases": ["nope"]}, "--case: unknown case 'nope'"),
                    ({"device": "gpu0"}, "bench: device 'gpu0' is not usable here")):
        with pytest.raises(TexreliefError, match=msg):
            run_bench(quick=True, out=lambda *a: None, **kw)
