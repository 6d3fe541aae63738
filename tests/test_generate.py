"""texrelief generate: WebDataset shards read back, same bytes, disjoint processes, resume after a kill."""
import errno
import glob
import hashlib
import json
import os
import signal
import subprocess
import sys
import tarfile
import time

import pytest
import torch

wds = pytest.importorskip("webdataset")

from texrelief import data as tdata  # noqa: E402
from texrelief.cli import main  # noqa: E402
from texrelief.data import decode_sample, render_samples, spec_from_dict  # noqa: E402
from texrelief.generate import generate  # noqa: E402

TINY = {"materials": [{"preset": "stones", "size": 16}, {"preset": "bricks", "size": 16}], "grid": 6,
        "image": {"width": 24, "height": 16}}


def spec_file(tmp_path, d=TINY):
    p = tmp_path / "spec.json"
    p.write_text(json.dumps(d))
    return p


def members(folder):
    """{member name: bytes} over every shard of a dataset folder."""
    out = {}
    for p in sorted(glob.glob(os.path.join(folder, "shard-*.tar"))):
        with tarfile.open(p) as t:
            for m in t.getmembers():
                assert m.name not in out, f"{m.name} twice"
                out[m.name] = t.extractfile(m).read()
    return out


def check_manifest(folder, count):
    man = json.loads((folder / "manifest.json").read_text())
    assert man["count"] == count and sum(s["count"] for s in man["shards"]) == count
    for s in man["shards"]:
        b = (folder / s["file"]).read_bytes()
        assert hashlib.sha256(b).hexdigest() == s["sha256"] and len(b) == s["bytes"]
    assert sorted(p.name for p in folder.glob("shard-*.tar")) == [s["file"] for s in man["shards"]]
    assert not list(folder.glob(".*.tmp"))
    return man


def test_webdataset_reads_back_every_sample(tmp_path):
    spec = spec_from_dict(TINY)
    out = tmp_path / "ds"
    r = generate(spec, out, count=5, shard_size=2, progress=False, log=lambda m: None)
    assert r["rendered"] == 5 and r["manifest"]
    man = check_manifest(out, 5)
    assert [s["file"] for s in man["shards"]] == ["shard-000000.tar", "shard-000001.tar", "shard-000002.tar"]
    assert man["seed"] == 0 and man["spec"] == tdata.spec_to_dict(spec)
    urls = [str(out / s["file"]) for s in man["shards"]]
    got = list(wds.WebDataset(urls, shardshuffle=False, empty_check=False).map(decode_sample))
    assert [g["key"] for g in got] == [f"{i:09d}" for i in range(5)]
    want = render_samples(spec, range(5))
    for g, w in zip(got, want):
        assert g["rgb"].shape == (3, 16, 24) and g["mask"].shape == (16, 24) and g["K"].shape == (3, 3)
        assert torch.equal(g["rgb"], torch.round(w["rgb"] * 255) / 255)
        for k in ("mask", "depth", "normal", "uv", "position", "K", "extrinsics"):
            assert torch.equal(g[k], w[k]), k
        assert g["params"] == w["params"]
    # webdataset's own decoders read the members too
    first = next(iter(wds.WebDataset(urls[:1], shardshuffle=False, empty_check=False).decode("rgb")))
    assert first["png"].shape == (16, 24, 3) and first["npz"]["depth"].shape == (16, 24)
    assert first["json"]["index"] == 0


def test_the_encoding_threads_write_the_samples_in_order_whatever_their_number(tmp_path, monkeypatch):
    """generate encodes a chunk's samples in generate.ENCODE_THREADS threads while the next chunk
    renders: the shards are the same bytes with one, two or five of them (samples in order)."""
    import texrelief.generate as G
    spec = spec_from_dict(TINY)
    monkeypatch.setattr(G, "RENDER_CHUNK", 3)  # (several chunks a shard, a partial one last)
    digests = []
    for n in (1, 2, 5):
        monkeypatch.setattr(G, "ENCODE_THREADS", n)
        out = tmp_path / f"ds{n}"
        generate(spec, out, count=11, shard_size=7, progress=False, log=lambda m: None)
        digests.append([hashlib.sha256((out / f).read_bytes()).hexdigest()
                        for f in ("shard-000000.tar", "shard-000001.tar")])
    assert digests[0] == digests[1] == digests[2]


def test_same_seed_same_bytes_and_any_layout_same_samples(tmp_path):
    spec = spec_from_dict(TINY)
    quiet = dict(progress=False, log=lambda m: None)
    generate(spec, tmp_path / "a", count=7, shard_size=3, **quiet)
    generate(spec, tmp_path / "b", count=7, shard_size=3, **quiet)
    for f in ("manifest.json", "shard-000000.tar", "shard-000002.tar"):
        assert (tmp_path / "a" / f).read_bytes() == (tmp_path / "b" / f).read_bytes(), f
    for k in range(3):  # three processes, in any order: the same files
        generate(spec, tmp_path / "c", count=7, shard_size=3, shard_index=(k + 1) % 3, num_shards=3, **quiet)
    assert (tmp_path / "c" / "manifest.json").read_bytes() == (tmp_path / "a" / "manifest.json").read_bytes()
    generate(spec, tmp_path / "d", count=7, shard_size=2, **quiet)
    a, d = members(tmp_path / "a"), members(tmp_path / "d")
    assert len(a) == 21 and a == d  # other shard boundaries, the same member bytes
    other = spec_from_dict({**TINY, "seed": 5})
    generate(other, tmp_path / "e", count=7, shard_size=3, **quiet)
    assert members(tmp_path / "e")["000000003.png"] != a["000000003.png"]


def test_torchrun_environment_splits_the_work(tmp_path, monkeypatch, capsys):
    spec = spec_file(tmp_path)
    out = tmp_path / "ds"
    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setenv("RANK", "1")
    assert main(["generate", str(spec), "--out", str(out), "--count", "5", "--shard-size", "2", "--quiet"]) == 0
    assert sorted(p.name for p in out.glob("shard-*.tar")) == ["shard-000001.tar"]
    assert not (out / "manifest.json").exists()
    assert "process 1 of 2" in capsys.readouterr().err
    monkeypatch.setenv("RANK", "0")
    assert main(["generate", str(spec), "--out", str(out), "--count", "5", "--shard-size", "2", "--quiet"]) == 0
    check_manifest(out, 5)
    capsys.readouterr()
    # explicit flags win over the environment
    assert main(["generate", str(spec), "--out", str(out), "--count", "5", "--shard-size", "2", "--quiet",
                 "--shard-index", "0", "--num-shards", "1"]) == 0
    assert "process" not in capsys.readouterr().err


def test_corrupt_shard_is_redone_and_a_grown_count_keeps_full_shards(tmp_path):
    spec = spec_from_dict(TINY)
    msgs = []
    generate(spec, tmp_path / "ds", count=5, shard_size=2, progress=False, log=msgs.append)
    p = tmp_path / "ds" / "shard-000001.tar"
    good = p.read_bytes()
    p.write_bytes(good[:1000] + bytes([good[1000] ^ 1]) + good[1001:])
    msgs.clear()
    r = generate(spec, tmp_path / "ds", count=5, shard_size=2, progress=False, log=msgs.append)
    assert r["rendered"] == 2 and r["kept"] == 2 and p.read_bytes() == good
    assert any("shard-000001.tar: checksum mismatch" in m for m in msgs)
    r = generate(spec, tmp_path / "ds", count=8, shard_size=2, progress=False, log=msgs.append)
    assert r["rendered"] == 4 and r["kept"] == 2  # the short last shard and one new one
    check_manifest(tmp_path / "ds", 8)


def test_each_shard_says_how_it_was_rendered_and_a_resume_another_way_is_said(tmp_path):
    """The sidecars and the manifest record device, compile, batch size and versions; resuming with
    another batch size (which changes float bits, not the samples) keeps the shards, says so, and the
    manifest lists each shard's own way."""
    spec, out = spec_from_dict(TINY), tmp_path / "ds"
    msgs = []
    generate(spec, out, count=3, shard_size=2, batch_size=1, progress=False, log=msgs.append)  # shard 1 of 2 here
    os.remove(out / "shard-000001.tar")  # (as if the run had stopped before it)
    first = json.loads((out / "shard-000000.json").read_text())["rendered"]
    assert first == {"device": "cpu", "compile": False, "batch_size": 1, "torch": torch.__version__,
                     "texrelief": __import__("texrelief").__version__}
    assert not any("note:" in m for m in msgs)
    msgs.clear()
    r = generate(spec, out, count=3, shard_size=2, batch_size=2, progress=False, log=msgs.append)
    assert r["kept"] == 1 and r["rendered"] == 1
    notes = [m for m in msgs if "note:" in m]
    assert len(notes) == 1 and "batch_size 1" in notes[0] and "batch_size 2" in notes[0], msgs
    assert "compile" not in notes[0] and "device" not in notes[0], notes  # only what differs
    man = check_manifest(out, 3)
    assert [sh["rendered"]["batch_size"] for sh in man["shards"]] == [1, 2]
    # the same way again: nothing to say; a sidecar of an earlier texrelief (no "rendered"): nothing either
    os.remove(out / "shard-000001.tar")
    msgs.clear()
    generate(spec, out, count=3, shard_size=2, batch_size=1, progress=False, log=msgs.append)
    assert not any("note:" in m for m in msgs), msgs
    side = json.loads((out / "shard-000000.json").read_text())
    del side["rendered"]
    (out / "shard-000000.json").write_text(json.dumps(side))
    os.remove(out / "shard-000001.tar")
    msgs.clear()
    generate(spec, out, count=3, shard_size=2, batch_size=2, progress=False, log=msgs.append)
    assert not any("note:" in m for m in msgs), msgs
    man = check_manifest(out, 3)
    assert "rendered" not in man["shards"][0] and man["shards"][1]["rendered"]["batch_size"] == 2


@pytest.mark.parametrize("args, match", [
    (["--count", "0"], r"--count: expected an integer in \[1"),
    (["--count", "3", "--shard-size", "0"], r"--shard-size: expected an integer in \[1"),
    (["--count", "3", "--shard-index", "2", "--num-shards", "2"], r"--shard-index: expected a value in \[0, 1\]"),
])
def test_bad_arguments_exit_2_and_write_nothing(tmp_path, capsys, args, match):
    import re
    out = tmp_path / "ds"
    assert main(["generate", str(spec_file(tmp_path)), "--out", str(out), "--quiet", *args]) == 2
    assert re.search(match, capsys.readouterr().err)
    assert not out.exists()


def test_bad_spec_and_other_dataset_exit_2(tmp_path, capsys):
    bad = spec_file(tmp_path, {**TINY, "camera": {"elevation": [0, 100]}})
    out = tmp_path / "ds"
    assert main(["generate", str(bad), "--out", str(out), "--count", "2", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "spec.json: camera.elevation[1]: expected a value in [-90, 90], got 100" in err and not out.exists()
    (tmp_path / "junk.png").write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(40))
    bad = spec_file(tmp_path, {**TINY, "materials": [{"albedo": "junk.png"}]})
    assert main(["generate", str(bad), "--out", str(out), "--count", "2", "--quiet"]) == 2
    assert "junk.png" in capsys.readouterr().err and not out.exists()  # maps are loaded before anything is written
    good = spec_file(tmp_path)
    assert main(["generate", str(good), "--out", str(out), "--count", "2", "--quiet"]) == 0
    assert main(["generate", str(good), "--out", str(out), "--count", "2", "--quiet", "--seed", "3"]) == 2
    assert "holds a dataset made with another spec, seed" in capsys.readouterr().err
    assert main(["generate", str(good), "--out", str(out), "--count", "1", "--shard-size", "1", "--quiet"]) == 2


@pytest.mark.parametrize("missing", ["isal", "webdataset"])
def test_a_missing_data_package_exits_2_naming_it_before_anything_is_written(tmp_path, monkeypatch, capsys, missing):
    """Without the data extra's isal (deflate) or webdataset (shards) generate says which package
    and extra, exit 2, before it makes the folder; --uncompressed needs no isal."""
    import builtins
    real = builtins.__import__

    def without(name, *a, **kw):
        if name == missing or name.startswith(missing + "."):
            raise ImportError(name)
        return real(name, *a, **kw)
    out = tmp_path / "ds"
    with monkeypatch.context() as m:
        m.setattr(builtins, "__import__", without)
        m.delitem(sys.modules, missing, raising=False)
        assert main(["generate", str(spec_file(tmp_path)), "--out", str(out), "--count", "2", "--quiet"]) == 2
        err = capsys.readouterr().err
        assert f"{missing} package" in err and "pip install 'texrelief[data]'" in err and not out.exists(), err
        if missing == "isal":
            assert main(["generate", str(spec_file(tmp_path)), "--out", str(out), "--count", "2", "--quiet",
                         "--uncompressed"]) == 0
    if missing == "isal":
        check_manifest(out, 2)


def test_full_disk_is_a_clear_error_and_keeps_complete_shards(tmp_path, monkeypatch, capsys):
    real = tdata.encode_sample
    calls = []

    def failing(sample, compress=True):
        calls.append(1)
        if len(calls) == 4:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real(sample, compress)

    monkeypatch.setattr("texrelief.generate.encode_sample", failing)
    out = tmp_path / "ds"
    assert main(["generate", str(spec_file(tmp_path)), "--out", str(out), "--count", "6", "--shard-size", "2",
                 "--quiet"]) == 1
    err = capsys.readouterr().err
    assert "No space left on device" in err and "complete shards" in err and "re-run" in err
    assert sorted(p.name for p in out.iterdir()) == ["shard-000000.json", "shard-000000.tar"]
    monkeypatch.setattr("texrelief.generate.encode_sample", real)
    assert main(["generate", str(spec_file(tmp_path)), "--out", str(out), "--count", "6", "--shard-size", "2",
                 "--quiet"]) == 0
    check_manifest(out, 6)


# ----------------------------------------------------------------------------- interrupted runs

KILL_SPEC = {**TINY, "grid": 30, "image": {"width": 64, "height": 64}}


def start(spec, out, count, shard_size):
    return subprocess.Popen([sys.executable, "-m", "texrelief", "generate", str(spec), "--out", str(out), "--count",
                             str(count), "--shard-size", str(shard_size), "--quiet", "--threads", "1"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def wait_for_first_shard(proc, out, timeout=120):
    t0 = time.monotonic()
    while not (out / "shard-000000.tar").exists():
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() - t0 < timeout, "no shard written"
        time.sleep(0.005)


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGINT, signal.SIGTERM], ids=["SIGKILL", "SIGINT", "SIGTERM"])
def test_interrupted_run_resumes_to_exactly_n_samples(tmp_path, sig):
    # 60 shards: the run takes seconds after its first, a window that a loaded machine's scheduling delay
    # between seeing that shard and the signal cannot close (at 40 samples it was about one second)
    spec, out, n = spec_file(tmp_path, KILL_SPEC), tmp_path / "ds", 120
    proc = start(spec, out, n, 2)
    wait_for_first_shard(proc, out)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=60)
    if sig != signal.SIGKILL:  # Ctrl-C, or SIGTERM from Slurm / torchrun: cleans up its temporary shard
        assert proc.returncode == 130 and "interrupted" in err, (proc.returncode, err)
        assert not list(out.glob(".*.tmp")), list(out.iterdir())
    else:
        assert proc.returncode == -signal.SIGKILL
    assert not (out / "manifest.json").exists(), f"the run did not stop at the signal: {err}"
    left = sorted(p.name for p in out.glob("shard-*.tar"))
    assert 1 <= len(left) < n // 2, left
    first = (out / "shard-000000.tar").read_bytes()
    proc = start(spec, out, n, 2)
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err
    assert f"{len(left)} complete" in err, err
    man = check_manifest(out, n)
    assert len(man["shards"]) == n // 2 and (out / "shard-000000.tar").read_bytes() == first
    keys = [k.split(".")[0] for k in members(out)]
    assert len(keys) == 3 * n and sorted(set(keys)) == [f"{i:09d}" for i in range(n)]
