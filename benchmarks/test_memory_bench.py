"""Peak memory of a render against the size of what it returns (issue 3, targets 4 and 5).

Each case runs in a fresh subprocess that returns its freed heap to the system
(``malloc_trim``) and resets the peak resident set size (Linux ``/proc/self/clear_refs``)
just before ``render()``; ``extra_info`` holds the peak,
the returned buffers, the maps, and ``ratio = peak / (buffers + maps)``. The
10000x10000 grid and the 64-view 1024x1024 batch run with ``TEXRELIEF_BENCH_HUGE=1``.

Each case is measured twice, in two subprocesses:

- ``ratio``, ``peak_MiB``: glibc's malloc as it is. Its mmap threshold rises with the blocks a
  process frees (up to 32 MiB), so after the warm-up render most of a render's buffers come from
  the heap. The heap was trimmed before the measure, and each block the render puts in a free
  part of it touches pages again. So this peak counts every page the render's blocks land on,
  wherever the allocator puts them (which moves from one process to the next), not only the
  blocks alive at once.
- ``live_ratio``, ``live_peak_MiB``: ``MALLOC_MMAP_THRESHOLD_=65536``. Every block of 64 KiB or
  more is then mapped when allocated and unmapped when freed, so the resident set follows the
  memory the render holds at each moment, and its peak is the most it holds at once.
"""
import json
import os
import subprocess
import sys

import pytest

from conftest import COMPILE, machine_info

HUGE = os.environ.get("TEXRELIEF_BENCH_HUGE") == "1"

CHILD = r"""
import json, sys, torch, texrelief as tr
grid, views, size, compile_ = map(int, sys.argv[1:5])
torch.set_num_threads(1)
mat = tr.Material.preset("stones")
scene = tr.Scene(material=mat, grid=grid)
from texrelief.bench import standard_views
cams = standard_views(views, size)  # the other benchmarks' views (until 2026-12: azimuth0 0 here)
if compile_:  # compiled before the measure: the compilation's own memory is not the render's
    tr.render(scene, cams, compile=True)
def status(k):
    for line in open("/proc/self/status"):
        if line.startswith(k):
            return int(line.split()[1]) * 1024
import ctypes, gc
gc.collect()
ctypes.CDLL("libc.so.6").malloc_trim(0)  # freed heap pages still resident would hide the render's peak
open("/proc/self/clear_refs", "w").write("5")
base = status("VmRSS:")
res = tr.render(scene, cams, compile=bool(compile_))
peak = status("VmHWM:") - base
out = sum(t.numel() * t.element_size() for t in (res.rgb, res.mask, res.depth, res.position, res.normal, res.uv,
                                                 res.albedo, res.ao, res.coverage))
maps = sum(getattr(mat, n).numel() * 4 for n in ("albedo", "height", "normal", "ao"))
print(json.dumps({"peak": peak, "outputs": out, "maps": maps}))
"""

# (grid, views, size, compiled): compiled, a coarse grid's chunks are wider (render.PIXELS_PER_CHUNK_COMPILED)
CASES = [(100, 32, 256, 0), (1000, 4, 512, 0)] + ([(100, 16, 256, 1)] if COMPILE[-1] else []) \
    + ([(10000, 1, 512, 0), (100, 64, 1024, 0)] if HUGE else [])


@pytest.mark.parametrize("grid,views,size,compile_", CASES,
                         ids=[f"grid{g}-{v}x{s}" + ("-compiled" if c else "") for g, v, s, c in CASES])
def test_peak_memory(benchmark, grid, views, size, compile_):
    benchmark.group = "peak-memory"
    box = {}

    def child(env=None):
        r = subprocess.run([sys.executable, "-c", CHILD, str(grid), str(views), str(size), str(compile_)],
                           capture_output=True, text=True, timeout=3000, env=env)
        assert r.returncode == 0, r.stderr
        return json.loads(r.stdout.strip().splitlines()[-1])

    def run():
        box.update(child())
    benchmark.pedantic(run, rounds=1, iterations=1)
    live = child(dict(os.environ, MALLOC_MMAP_THRESHOLD_="65536"))  # (see the module docstring)
    benchmark.extra_info.update(machine_info(1))
    benchmark.extra_info.update({k: v for k, v in box.items()})
    base = box["outputs"] + box["maps"]
    benchmark.extra_info["peak_MiB"] = box["peak"] / 2 ** 20
    benchmark.extra_info["ratio"] = box["peak"] / base
    benchmark.extra_info["live_peak"] = live["peak"]
    benchmark.extra_info["live_peak_MiB"] = live["peak"] / 2 ** 20
    benchmark.extra_info["live_ratio"] = live["peak"] / base
