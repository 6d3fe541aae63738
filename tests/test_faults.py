"""Faults in ``texrelief generate``: a full disk, a killed process or DataLoader worker, a crash at each write step.

Each test ends where a user would: the same command re-run completes the dataset, byte for byte the same
as a run that met no fault.
"""
import errno
import glob
import hashlib
import json
import os
import signal
import subprocess
import sys
import time

import pytest
import torch

pytest.importorskip("webdataset")

from texrelief import generate as gen  # noqa: E402
from texrelief._checks import MapError  # noqa: E402
from texrelief.cli import main  # noqa: E402
from texrelief.data import RenderDataset, collate  # noqa: E402

TINY = {"materials": [{"preset": "stones", "size": 16}, {"preset": "bricks", "size": 16}], "grid": 6,
        "image": {"width": 24, "height": 16}}
N, S = 6, 2  # three shards of two samples; the faults hit the second one


def spec_file(folder, d=TINY):
    p = folder / "spec.json"
    p.write_text(json.dumps(d))
    return p


def argv(spec, out, count=N, *extra):
    return ["generate", str(spec), "--out", str(out), "--count", str(count), "--shard-size", str(S), "--quiet",
            "--threads", "1", *extra]


def run_main(args, capsys=None):
    """``main(args)`` -> (exit status, stderr), leaving torch's thread count as it was."""
    n = torch.get_num_threads()
    try:
        rc = main(args)
    finally:
        torch.set_num_threads(n)
    return rc, capsys.readouterr().err if capsys else ""


def files(folder) -> dict:
    """{name: bytes} of every file in a dataset folder, hidden ones included."""
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


def complete_shards(folder) -> list:
    """The shard tars in ``folder``, each checked complete against its sidecar; nothing half-written around."""
    tars = sorted(p.name for p in folder.glob("shard-*.tar"))
    for t in tars:
        side = json.loads((folder / t.replace(".tar", ".json")).read_text())
        b = (folder / t).read_bytes()
        assert len(b) == side["bytes"] and hashlib.sha256(b).hexdigest() == side["sha256"], t
    return tars


def assert_clean_end(folder, want):
    """The folder is exactly a fault-free run's: N unique samples, the same bytes, no temporary file."""
    got = files(folder)
    assert sorted(got) == sorted(want), sorted(got)
    for name in want:
        assert got[name] == want[name], name
    man = json.loads(got["manifest.json"])
    assert [s["file"] for s in man["shards"]] == [gen.shard_name(s) for s in range(man["num_shards"])]
    assert sum(s["count"] for s in man["shards"]) == man["count"]
    complete_shards(folder)


@pytest.fixture(scope="module")
def clean(tmp_path_factory):
    """{name: bytes} of a fault-free run of TINY, N samples."""
    d = tmp_path_factory.mktemp("clean")
    rc, _ = run_main(argv(spec_file(d), d / "ds"))
    assert rc == 0
    return files(d / "ds")


# ----------------------------------------------------------------------------- a full disk

class _FullFile:
    """A file opened for writing on a disk that fills after ``room`` bytes: the write that does not fit
    writes what fits, then raises ENOSPC (without a file name, as a real write does)."""

    def __init__(self, f, room):
        self.f, self.room = f, room

    def write(self, b):
        if len(b) > self.room:
            self.f.write(bytes(b[:self.room]))
            self.room = 0
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        self.room -= len(b)
        return self.f.write(b)

    def __getattr__(self, name):
        return getattr(self.f, name)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.f.close()


def _is_tmp_of(path, final) -> bool:
    """Whether ``path`` is generate's temporary file for ``final`` (``.FINAL.HOST.PID.tmp``)."""
    b = os.path.basename(os.fsdecode(path))
    return b.startswith(f".{final}.") and b.endswith(".tmp")


def _fill_disk(monkeypatch, step, final):
    """Make ``step`` of writing ``final`` (a file name in the dataset folder) fail with ENOSPC."""
    enospc = OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
    if step == "write":  # generate.py's open(): shard, sidecar and manifest temporaries
        def fake_open(path, mode="r", *a, **k):
            f = open(path, mode, *a, **k)
            return _FullFile(f, 12000 if final.endswith(".tar") else 100) if _is_tmp_of(path, final) else f
        monkeypatch.setattr(gen, "open", fake_open, raising=False)
    elif step == "fsync":
        real = os.fsync

        def fake_fsync(fd):
            if _is_tmp_of(os.readlink(f"/proc/self/fd/{fd}"), final):
                raise enospc
            return real(fd)
        monkeypatch.setattr(os, "fsync", fake_fsync)
    elif step == "rename":  # no room for the new directory entry
        real = os.replace

        def fake_replace(src, dst, **k):
            if _is_tmp_of(src, final):
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), src, None, dst)
            return real(src, dst, **k)
        monkeypatch.setattr(os, "replace", fake_replace)
    else:
        raise ValueError(step)


@pytest.mark.skipif(not os.path.isdir("/proc/self/fd"), reason="finds an fsync's file through /proc")
@pytest.mark.parametrize("step, final", [
    ("write", "shard-000001.tar"), ("fsync", "shard-000001.tar"), ("write", "shard-000001.json"),
    ("fsync", "shard-000001.json"), ("rename", "shard-000001.json"), ("rename", "shard-000001.tar"),
    ("write", "manifest.json"), ("fsync", "manifest.json"), ("rename", "manifest.json"),
])
def test_full_disk_is_a_clear_error_keeps_complete_shards_and_resumes(tmp_path, monkeypatch, capsys, clean, step,
                                                                      final):
    spec, out = spec_file(tmp_path), tmp_path / "ds"
    with monkeypatch.context() as m:
        _fill_disk(m, step, final)
        rc, err = run_main(argv(spec, out), capsys)
    assert rc == 1, err
    # the cause, the file (its final name, not a hidden temporary one), and what to do
    assert f"No space left on device ({out / final})" in err, err
    assert "complete shards" in err and "are kept" in err and "re-run the same command" in err, err
    kept = ["shard-000000.tar", "shard-000001.tar", "shard-000002.tar"] if final == "manifest.json" else \
        ["shard-000000.tar"]
    assert complete_shards(out) == kept
    left = files(out)
    # no temporary file, no partial shard, no sidecar without its shard, no manifest
    assert sorted(left) == sorted(kept + [k.replace(".tar", ".json") for k in kept]), sorted(left)
    for name in left:
        assert left[name] == clean[name], name
    rc, err = run_main(argv(spec, out), capsys)
    assert rc == 0, err
    assert f"{len(kept)} complete" in err, err
    assert_clean_end(out, clean)


# ----------------------------------------------------------------------------- a crash at each write step

def _cli(spec, out, count=N, *extra, env=None):
    return subprocess.Popen([sys.executable, "-m", "texrelief", *argv(spec, out, count, *extra)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, **(env or {})})


@pytest.mark.parametrize("point, n, kept, debris", [
    ("sample", 1, 0, ".shard-000000.tar.*.tmp"),   # the first sample in the first temporary tar: nothing complete
    ("sample", 3, 1, ".shard-000001.tar.*.tmp"),   # mid-way through the second shard
    ("tar-synced", 2, 1, ".shard-000001.tar.*.tmp"),  # the second tar complete on disk, at its temporary name
    ("sidecar-tmp", 2, 1, ".shard-000001.json.*.tmp"),  # its sidecar at a temporary name
    ("sidecar-placed", 2, 1, "shard-000001.json"),  # the sidecar in place, the tar not yet renamed
    ("tar-placed", 2, 2, None),                     # the tar renamed, the folder not yet fsynced
    ("manifest-tmp", 1, 3, ".manifest.json.*.tmp"),  # every shard complete, the manifest at a temporary name
])
def test_resume_after_a_crash_at_any_write_step(tmp_path, capsys, clean, point, n, kept, debris):
    assert point in gen.FAULT_POINTS
    spec, out = spec_file(tmp_path), tmp_path / "ds"
    proc = _cli(spec, out, env={gen.FAULT_ENV: f"{point}:{n}"})
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == gen.FAULT_EXIT, (proc.returncode, err)
    assert not (out / "manifest.json").exists()
    if debris:  # the crash came where it was meant to, and left what a kill there leaves
        assert list(out.glob(debris)), sorted(p.name for p in out.iterdir())
    # whatever the crash left behind, a shard-*.tar that exists is complete
    assert len(complete_shards(out)) == kept, sorted(p.name for p in out.iterdir())
    rc, err = run_main(argv(spec, out), capsys)
    assert rc == 0, err
    assert f"{kept} complete" in err, err
    assert_clean_end(out, clean)


def test_fault_hook_rejects_an_unknown_point(monkeypatch):
    monkeypatch.setenv(gen.FAULT_ENV, "smaple:1")
    with pytest.raises(RuntimeError, match="expected POINT:N with POINT one of sample, tar-synced"):
        gen._fault("sample")
    monkeypatch.delenv(gen.FAULT_ENV)
    gen._fault("sample")  # unset: nothing


# ----------------------------------------------------------------------------- a killed process of K = 2

KILL_SPEC = {**TINY, "grid": 20, "image": {"width": 64, "height": 64}}


def test_a_killed_process_of_two_resumes_and_the_manifest_lists_every_shard_once(tmp_path, capsys):
    # 36 shards, 18 per process: process 0 takes a second or more to write its own, a window that a loaded
    # machine's scheduling delay between its first shard and the SIGKILL cannot close
    spec, out, n = spec_file(tmp_path, KILL_SPEC), tmp_path / "ds", 72
    shards, mine = n // S, n // S // 2
    procs = [_cli(spec, out, n, "--shard-index", str(i), "--num-shards", "2") for i in (0, 1)]
    t0 = time.monotonic()
    while not (out / "shard-000000.tar").exists():  # process 0's first shard
        assert procs[0].poll() is None, procs[0].communicate()
        assert time.monotonic() - t0 < 120, "no shard written"
        time.sleep(0.005)
    procs[0].send_signal(signal.SIGKILL)
    procs[0].communicate(timeout=60)
    assert procs[0].returncode == -signal.SIGKILL
    _, err = procs[1].communicate(timeout=120)
    assert procs[1].returncode == 0, err
    assert "this process's shards are complete" in err and not (out / "manifest.json").exists(), err
    have = complete_shards(out)
    assert all(gen.shard_name(s) in have for s in range(1, shards, 2))  # the survivor finished all of its own
    done0 = [t for t in have if int(t[6:12]) % 2 == 0]
    assert 1 <= len(done0) < mine, have  # killed mid-run
    rc, err = run_main(argv(spec, out, n, "--shard-index", "0", "--num-shards", "2"), capsys)
    assert rc == 0, err
    assert f"{mine} of {shards} shards, {len(done0)} complete" in err, err
    assert f"all {shards} shards ({n} samples) complete" in err, err
    rc, _ = run_main(argv(spec, tmp_path / "clean", n), capsys)
    assert rc == 0
    assert_clean_end(out, files(tmp_path / "clean"))
    man = json.loads((out / "manifest.json").read_text())
    assert [s["first"] for s in man["shards"]] == list(range(0, n, S))


# ----------------------------------------------------------------------------- DataLoader workers

class _KillsWorker1(RenderDataset):
    """A RenderDataset whose DataLoader worker 1 is killed (SIGKILL, as the OOM killer does) on its first batch."""

    def __getitems__(self, indices):
        info = torch.utils.data.get_worker_info()
        if info is not None and info.id == 1:
            os.kill(os.getpid(), signal.SIGKILL)
        return super().__getitems__(indices)


def test_a_killed_dataloader_worker_is_an_error_not_a_hang():
    ds = _KillsWorker1({**TINY, "image": {"width": 8, "height": 8}, "grid": 2}, length=8)
    # No ``timeout=``: with one, DataLoader blocks on its queue for the whole timeout and looks at its workers
    # only then, so a death that its SIGCHLD handler's error misses (raised inside some object's ``__del__``
    # during garbage collection, it is swallowed: a CI run saw exactly that) was found after the 30 s.
    # Without one it also checks every worker's liveness every MP_STATUS_CHECK_INTERVAL (5 s), which a
    # swallowed signal cannot defeat.
    dl = torch.utils.data.DataLoader(ds, batch_size=2, num_workers=2, collate_fn=collate)
    t0 = time.monotonic()
    with pytest.raises(RuntimeError, match=r"DataLoader worker \(pid.*(is killed by signal|exited unexpectedly)"):
        for _ in dl:
            pass
    assert time.monotonic() - t0 < 25  # found out at once (the signal) or at the first 5 s liveness check


def test_a_dataloader_worker_that_cannot_read_a_map_names_the_file(tmp_path):
    import imageio.v3 as iio
    import numpy as np
    iio.imwrite(tmp_path / "rock_albedo.png", np.full((8, 8, 3), 128, np.uint8))
    iio.imwrite(tmp_path / "rock_height.png", np.full((8, 8), 100, np.uint8))
    (tmp_path / "spec.json").write_text(json.dumps({"materials": [{"folder": "."}], "grid": 2,
                                                     "image": {"width": 8, "height": 8}}))
    ds = RenderDataset(str(tmp_path / "spec.json"), length=4)  # checked and resolved here; maps read in the workers
    os.remove(tmp_path / "rock_height.png")  # gone by the time a worker reads it
    dl = torch.utils.data.DataLoader(ds, batch_size=1, num_workers=2, collate_fn=collate, timeout=30)
    with pytest.raises(MapError, match=r"(?s)Caught MapError in DataLoader worker process.*rock_height\.png"):
        for _ in dl:
            pass


def test_stale_temporaries_of_a_dead_process_are_removed_and_live_ones_kept(tmp_path):
    """What a SIGKILL leaves (``.NAME.HOST.PID.tmp`` of a dead pid) goes at the next run; a live process's stays."""
    out = tmp_path / "ds"
    out.mkdir()
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    host = gen.socket.gethostname()
    names = [f".{f}.{host}.{pid}.tmp" for f in ("shard-000001.tar", "shard-000001.json", "manifest.json")
             for pid in (dead.pid, os.getpid())]
    for nm in names:
        (out / nm).write_bytes(b"partial")
    gen._remove_stale_tmp(str(out), [0, 1])
    assert sorted(p.name for p in out.iterdir()) == sorted(nm for nm in names if nm.endswith(f".{os.getpid()}.tmp"))
    assert glob.glob(str(out / "*.tar")) == []
