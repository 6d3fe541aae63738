"""Shared set-up of the benchmarks: device, threads and the machine record.

Environment: ``TEXRELIEF_BENCH_DEVICE`` (default cpu), ``TEXRELIEF_BENCH_THREADS``
(comma list, default ``1,2``), ``TEXRELIEF_BENCH_COMPILE=1`` to add the
torch.compile variants, ``TEXRELIEF_BENCH_HUGE=1`` for the 10000x10000 grid,
``TEXRELIEF_TUNE_ALLOCATOR=0`` to leave glibc's malloc as it is (see texrelief.allocator).
Every benchmark records device, torch version, threads and the git commit in
``extra_info``; views/s is ``extra_info['views_per_s']`` (from the median), and
``extra_info['page_faults']`` the median of the timed rounds' minor page faults (first touches
of fresh memory, ~2.8 us each on the AMD machines: a slow run that shows thousands paid for
memory, one that shows none was slowed by something else).
"""
import os
import platform
import subprocess

import pytest
import torch

from texrelief.allocator import tune_allocator_unless_disabled

DEVICE = torch.device(os.environ.get("TEXRELIEF_BENCH_DEVICE", "cpu"))
# freed buffers stay in the process, as in the texrelief command: otherwise glibc's self-adjusting
# thresholds make a run pay page faults or not by the luck of its history (see texrelief.allocator)
ALLOCATOR_TUNED = tune_allocator_unless_disabled()
THREADS = [int(t) for t in os.environ.get("TEXRELIEF_BENCH_THREADS", "1,2").split(",") if t]
#: the compile= variants the benchmarks run (``TEXRELIEF_BENCH_COMPILE=1``: eager and compiled)
COMPILE = [False, True] if os.environ.get("TEXRELIEF_BENCH_COMPILE") == "1" else [False]


def commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                              cwd=os.path.dirname(__file__), timeout=10).stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


COMMIT = commit()


def sync():
    if DEVICE.type == "cuda":
        torch.cuda.synchronize(DEVICE)


def machine_info(threads: int) -> dict:
    name = torch.cuda.get_device_name(DEVICE) if DEVICE.type == "cuda" else platform.processor() or platform.machine()
    return {"device": str(DEVICE), "device_name": name, "torch": torch.__version__, "threads": threads,
            "commit": COMMIT, "cpus": os.cpu_count(), "allocator": "tuned" if ALLOCATOR_TUNED else "default"}


@pytest.fixture(params=THREADS, ids=lambda t: f"threads{t}")
def threads(request):
    old = torch.get_num_threads()
    torch.set_num_threads(request.param)
    yield request.param
    torch.set_num_threads(old)


def _minor_faults() -> int:
    """Minor page faults of this process so far (first touches of fresh memory: ~2.8 us each on
    the AMD machines), 0 where getrusage is missing."""
    try:
        import resource
    except ImportError:  # (Windows)
        return 0
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt


def run_views(benchmark, fn, views: int, threads: int, rounds: int = 5, **extra):
    """Benchmark ``fn`` (synchronised), one warm-up, and record views/s from the median."""
    faults = []

    def call():
        f0 = _minor_faults()
        out = fn()
        sync()
        faults.append(_minor_faults() - f0)
        return out
    call()  # warm-up (and compilation for the compiled variants)
    faults.clear()
    benchmark.pedantic(call, rounds=rounds, iterations=1, warmup_rounds=0)
    if benchmark.stats is None:  # --benchmark-disable: the body ran once, nothing to record
        return
    med = benchmark.stats.stats.median
    benchmark.extra_info.update(machine_info(threads))
    benchmark.extra_info.update(extra)
    benchmark.extra_info["views"] = views
    benchmark.extra_info["views_per_s"] = views / med
    benchmark.extra_info["ms_per_view"] = 1000 * med / views
    if faults:
        benchmark.extra_info["page_faults"] = sorted(faults)[len(faults) // 2]
