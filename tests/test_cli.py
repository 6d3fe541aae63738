"""The texrelief command: outputs as SCENE.md says, exit status 2 and no partial output on bad input."""
import json
import os
import platform
import subprocess
import sys

import numpy as np
import pytest

import imageio.v3 as iio


def run(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "texrelief", *args], capture_output=True, text=True, cwd=cwd,
                          timeout=600)


def small_scene(tmp_path, **over):
    d = {"material": {"preset": "bricks", "size": 64}, "grid": 10, "normal": "map",
         "parallax": {"mode": "occlusion", "layers": 8},
         "cameras": [{"eye": [0, 1.5, 2.0]}, {"eye": [1.5, 1.0, 1.0], "fov_y": 50}, {"eye": [0, 3, 0.01]}],
         "image": {"width": 40, "height": 30}}
    d.update(over)
    p = tmp_path / "scene.json"
    p.write_text(json.dumps(d))
    return p


def test_help_explains_the_commands():
    r = run("--help")
    assert r.returncode == 0 and "render" in r.stdout
    r = run("render", "--help")
    assert r.returncode == 0 and "buffers.npz" in r.stdout and "--batch" in r.stdout and "--device" in r.stdout


def test_render_scene_file_writes_what_the_page_says(tmp_path):
    p = small_scene(tmp_path)
    out = tmp_path / "out"
    r = run("render", str(p), "--out", str(out), "--batch", "2")
    assert r.returncode == 0, r.stderr
    assert "rendered 3 views in" in r.stdout and "ms/view" in r.stdout
    assert sorted(os.listdir(out)) == ["buffers.npz", "rgb_0000.png", "rgb_0001.png", "rgb_0002.png"]
    z = np.load(out / "buffers.npz")
    shapes = {"rgb": (3, 30, 40, 3), "mask": (3, 30, 40), "depth": (3, 30, 40), "normal": (3, 30, 40, 3),
              "uv": (3, 30, 40, 2), "position": (3, 30, 40, 3)}
    assert set(z.files) == set(shapes)
    for k, s in shapes.items():
        assert z[k].shape == s and z[k].dtype == np.float32, k
    for i in range(3):
        png = iio.imread(out / f"rgb_{i:04d}.png")
        assert png.shape == (30, 40, 3) and png.dtype == np.uint8
        assert np.array_equal(png, np.floor(255 * np.clip(z["rgb"][i].astype(np.float64), 0, 1) + 0.5).astype(np.uint8))
    m = z["mask"].astype(bool)
    assert m.any() and (~m).any()
    assert (z["depth"][~m] == 0).all() and (z["depth"][m] > 0).all()


def test_default_render_needs_no_files(tmp_path):
    out = tmp_path / "out"
    r = run("render", "--out", str(out), cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    files = sorted(os.listdir(out))
    assert files == ["buffers.npz", "contact_sheet.png"] + [f"rgb_{i:04d}.png" for i in range(8)] + ["scene.json"]
    sheet = iio.imread(out / "contact_sheet.png")
    assert sheet.shape[0] > 2 * 256 and sheet.shape[1] > 2 * 256
    z = np.load(out / "buffers.npz")
    assert z["rgb"].shape == (8, 256, 256, 3)
    # the written scene re-renders the same images
    out2 = tmp_path / "again"
    r = run("render", str(out / "scene.json"), "--out", str(out2))
    assert r.returncode == 0, r.stderr
    assert np.array_equal(np.load(out2 / "buffers.npz")["rgb"], z["rgb"])


@pytest.mark.parametrize("content,msg", [
    ("{not json", "not valid JSON"),
    (json.dumps({"grid": 0}), "grid: expected an integer"),
    (json.dumps({"parallax": {"mode": "warp"}}), "parallax.mode"),
    (json.dumps({"material": {"albedo": "missing.png"}}), "missing.png: no such file"),
    (json.dumps({"cameras": [{"eye": [0, 0, 0]}]}), "equals target"),
    (json.dumps({"image": {"width": 0}}), "image.width"),
    (json.dumps({"unknown": 1}), "unknown key 'unknown'"),
])
def test_bad_input_exit_2_and_nothing_written(tmp_path, content, msg):
    p = tmp_path / "bad.json"
    p.write_text(content)
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("earlier work")
    r = run("render", str(p), "--out", str(out))
    assert r.returncode == 2
    assert msg in r.stderr and "Traceback" not in r.stderr
    assert os.listdir(out) == ["keep.txt"] and (out / "keep.txt").read_text() == "earlier work"
    assert sorted(os.listdir(tmp_path)) == ["bad.json", "out"]  # no temporary folder left behind


def test_empty_and_corrupt_images_exit_2(tmp_path):
    (tmp_path / "empty.png").write_bytes(b"")
    (tmp_path / "bad.png").write_bytes(b"\x89PNG\r\n\x1a\n" + b"\x00" * 40)
    for name, msg in (("empty.png", "empty file"), ("bad.png", "bad.png")):
        p = small_scene(tmp_path, material={"height": name})
        r = run("render", str(p), "--out", str(tmp_path / "o"))
        assert r.returncode == 2 and msg in r.stderr and "Traceback" not in r.stderr
        assert not (tmp_path / "o").exists()


def test_bad_options_exit_2(tmp_path):
    p = small_scene(tmp_path)
    assert run("render", str(p), "--out", str(tmp_path / "o"), "--batch", "0").returncode == 2
    r = run("render", str(p), "--out", str(tmp_path / "o"), "--device", "nonsense")
    assert r.returncode == 2 and "--device" in r.stderr
    assert not (tmp_path / "o").exists()


def test_bench_prints_views_per_second():
    r = run("bench", "--quick", "--rounds", "1", "--threads", "1", "--case", "default")
    assert r.returncode == 0, r.stderr
    assert "torch" in r.stdout and "threads" in r.stdout and "commit" in r.stdout
    # the command keeps freed buffers (texrelief.tune_allocator) where the C library is glibc
    glibc = platform.system() == "Linux" and platform.libc_ver()[0] == "glibc"
    assert ("allocator tuned" if glibc else "allocator default") in r.stdout
    line = [l for l in r.stdout.splitlines() if l.strip().startswith("default")][0]
    assert float(line.split()[1]) > 0 and "views/s" in line
    assert run("bench", "--rounds", "0").returncode == 2
    r = run("bench", "--views", "0")
    assert r.returncode == 2 and "--views" in r.stderr


@pytest.mark.parametrize("quick, views", [(False, None), (True, None), (True, 3)])
def test_bench_lines_say_the_sizes_that_were_rendered(monkeypatch, quick, views):
    """Each line of ``texrelief bench`` (and ``--quick``, ``--views N``) names the views, the image
    size and, where it names one, the grid of the renders it timed (recorded here, not made)."""
    import importlib
    import re

    from texrelief.bench import CASES, run_bench
    rm = importlib.import_module("texrelief.render")  # (the module: ``texrelief.render`` is the function)
    calls = []
    monkeypatch.setattr(rm, "render", lambda scene, cams, **kw: calls.append((scene.grid, len(cams), cams.width,
                                                                                cams.height)))
    lines = []
    run_bench(quick=quick, rounds=1, out=lines.append, views=views)
    assert len(lines) == 1 + len(CASES) and len(calls) == 2 * len(CASES)  # a warm-up and one round each
    for i, (case, line) in enumerate(zip(CASES, lines[1:])):
        grid, n, w, h = calls[2 * i]
        assert calls[2 * i + 1] == calls[2 * i] and line.split()[0] == case
        said = re.search(r"(\d+) views at (\d+)x(\d+)\)$", line)
        assert said and tuple(int(x) for x in said.groups()) == (n, w, h), line
        g = re.search(r"(\d+)x(\d+) displaced grid", line)
        assert g is None or tuple(int(x) for x in g.groups()) == (grid, grid), line
        assert g is not None or case in ("image", "pom"), line
    if views:
        assert {v for _, v, _, _ in calls} == {views}
    if quick:  # the quick sizes are smaller
        assert all(v * w * h <= 16 * 256 * 256 for _, v, w, h in calls)


def test_bench_says_how_compiled_cpu_loops_are_threaded(monkeypatch):
    """Compiled on a CPU, ``texrelief bench``'s first line says whether Inductor's loops are sized at
    run time (texrelief._compile): on several threads unless ``TEXRELIEF_DYNAMIC_THREADS=0``, never on
    one; eager lines say nothing of it (recorded renders here, nothing compiled)."""
    import importlib

    import torch

    from texrelief.bench import run_bench
    rm = importlib.import_module("texrelief.render")
    monkeypatch.setattr(rm, "render", lambda scene, cams, **kw: None)
    threads = torch.get_num_threads()

    def header(**kw):
        lines = []
        run_bench(rounds=1, out=lines.append, cases=["default"], **kw)
        return lines[0]
    try:
        assert "dynamic threads on" in header(compile=True, threads=2)
        assert "dynamic threads off" in header(compile=True, threads=1)
        assert "dynamic threads" not in header(compile=False, threads=2)
        monkeypatch.setenv("TEXRELIEF_DYNAMIC_THREADS", "0")
        assert "dynamic threads off" in header(compile=True, threads=2)
    finally:
        torch.set_num_threads(threads)


def test_an_out_folder_that_cannot_be_made_is_refused_before_any_work(tmp_path):
    (tmp_path / "afile").write_text("a file, not a folder")
    p = small_scene(tmp_path)
    for cmd in (["render", str(p), "--out", str(tmp_path / "afile" / "o")],
                ["figures", "--out", str(tmp_path / "afile" / "f"), "--no-study"],
                ["figures", "--out", str(tmp_path / "f"), "--docs", str(tmp_path / "afile" / "d"), "--no-study"],
                ["generate", "--out", str(tmp_path / "afile" / "d"), "--count", "2"]):
        r = run(*cmd)
        flag = "--docs" if "--docs" in cmd else "--out"
        assert r.returncode == 2, cmd
        assert f"error: {flag} " in r.stderr and "cannot create the folder" in r.stderr, r.stderr
        assert str(tmp_path / "afile") in r.stderr and "Traceback" not in r.stderr
        assert "rendered" not in r.stdout  # refused before the renders
        assert sorted(os.listdir(tmp_path)) == ["afile", "scene.json"], cmd  # nothing made, no temporary left


def test_a_failed_write_exits_1_naming_the_file_and_keeps_the_folder(tmp_path, monkeypatch, capsys):
    import errno
    from texrelief import cli
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("earlier work")

    def full_disk(path, **arrays):
        raise OSError(errno.ENOSPC, "No space left on device", str(path))
    monkeypatch.setattr(np, "savez", full_disk)
    assert cli.main(["render", "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert "texrelief render: error: No space left on device: " in err and "buffers.npz" in err
    assert os.listdir(out) == ["keep.txt"] and (out / "keep.txt").read_text() == "earlier work"
    assert sorted(os.listdir(tmp_path)) == ["out"]  # the temporary folder removed


def test_render_shows_progress_for_long_work_and_none_with_quiet(tmp_path, monkeypatch, capsys):
    """``texrelief render`` draws a bar on stderr for the rendering (views) and the writing (files)
    once each has lasted ``BAR_DELAY_S`` (0 here: every update drawn), clears it, and ends with its
    one ``rendered`` line on stdout; with ``--quiet`` stderr stays empty, and so it does for work
    shorter than the delay."""
    from texrelief import cli
    p = small_scene(tmp_path)  # 3 cameras
    monkeypatch.setattr(cli, "BAR_DELAY_S", 0)
    assert cli.main(["render", str(p), "--out", str(tmp_path / "a")]) == 0
    out, err = capsys.readouterr()
    assert out.startswith("rendered 3 views in") and len(out.strip().splitlines()) == 1
    assert "render:" in err and "/3 [" in err and "view/s" in err, err
    assert "write:" in err and "/4 [" in err and "file/s" in err, err  # 3 PNGs + buffers.npz
    assert sorted(os.listdir(tmp_path / "a")) == ["buffers.npz", "rgb_0000.png", "rgb_0001.png", "rgb_0002.png"]
    bars = []  # what each bar was told (tqdm draws at most every 0.1 s: the counts, not the drawing)

    class Bar:
        def __init__(self, args, total, desc, unit):
            self.total, self.desc, self.n, self.closed = total, desc, 0, False
            bars.append(self)

        def update(self, k):
            self.n += k

        def close(self):
            self.closed = True
    monkeypatch.setattr(cli, "_bar", Bar)
    assert cli.main(["render", str(p), "--out", str(tmp_path / "a2"), "--batch", "1"]) == 0
    capsys.readouterr()
    assert [(b.desc, b.total, b.n, b.closed) for b in bars] == [("render", 3, 3, True), ("write", 4, 4, True)]
    monkeypatch.undo()
    monkeypatch.setattr(cli, "BAR_DELAY_S", 0)
    assert cli.main(["render", str(p), "--out", str(tmp_path / "b"), "--quiet"]) == 0
    out, err = capsys.readouterr()
    assert out.startswith("rendered 3 views in") and err == ""
    monkeypatch.setattr(cli, "BAR_DELAY_S", 1e6)
    assert cli.main(["render", str(p), "--out", str(tmp_path / "c")]) == 0
    assert capsys.readouterr().err == ""


def test_render_says_it_compiles_first(tmp_path, monkeypatch, capsys):
    """With ``--compile`` a note on stderr says the first compiled call takes a while (none with
    ``--quiet``); the renders themselves are recorded here, nothing compiled."""
    import importlib

    from texrelief import cli
    rm = importlib.import_module("texrelief.render")
    real = rm.render
    calls = []

    def recorded(scene, cams, **kw):
        calls.append(kw.get("compile"))
        return real(scene, cams, **dict(kw, compile=False))
    monkeypatch.setattr(rm, "render", recorded)
    p = small_scene(tmp_path)
    assert cli.main(["render", str(p), "--out", str(tmp_path / "a"), "--compile"]) == 0
    err = capsys.readouterr().err
    assert "compiling" in err and "10-60 s" in err and calls and all(calls)
    assert cli.main(["render", str(p), "--out", str(tmp_path / "b"), "--compile", "--quiet"]) == 0
    assert capsys.readouterr().err == ""


def test_bench_names_the_commit_from_git_or_from_texrelief_commit(monkeypatch):
    """``texrelief bench``'s first line names this checkout's commit as git says it, or
    ``TEXRELIEF_COMMIT`` where set (a copy without ``.git``: the GPU machine's)."""
    import importlib
    import os
    import shutil
    import subprocess

    from texrelief.bench import run_bench
    rm = importlib.import_module("texrelief.render")
    monkeypatch.setattr(rm, "render", lambda scene, cams, **kw: None)

    def header():
        lines = []
        run_bench(rounds=1, out=lines.append, cases=["default"])
        return lines[0]
    monkeypatch.setenv("TEXRELIEF_COMMIT", "0123abc")
    assert "commit 0123abc," in header()
    monkeypatch.delenv("TEXRELIEF_COMMIT")
    here = os.path.dirname(os.path.abspath(__file__))
    git = shutil.which("git") and subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                                                 text=True, cwd=here).stdout.strip()
    assert f"commit {git or 'unknown'}," in header()
