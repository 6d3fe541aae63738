"""``texrelief bench``: views/s of the standard cases, to compare machines.

Prints one line per case with the median of a few timed runs (after a
warm-up), and the device, threads, torch version and commit. The benchmark
suite proper (with saved baselines and comparisons) is ``pytest benchmarks/``.
"""
from __future__ import annotations

import os
import platform
import statistics
import subprocess
import time

#: the standard cases: what each renders, with ``{grid}``, ``{views}`` and ``{size}`` from :data:`SIZES`
_WHAT = {
    "default": "stones, {grid}x{grid} displaced grid, normal map, AO, Phong; {views} views at {size}x{size}",
    "image": "the default case returning the image alone (outputs=(), no label buffers); {views} views at {size}x{size}",
    "pom": "bricks, flat, occlusion parallax, 32 layers; {views} views at {size}x{size}",
    "grid1000": "stones, {grid}x{grid} displaced grid; {views} views at {size}x{size}",
}
#: (grid, views, image side) of each case, and with ``--quick`` (the fine grid's quick stand-in is 300x300)
SIZES = {
    False: {"default": (100, 16, 256), "image": (100, 16, 256), "pom": (100, 16, 256), "grid1000": (1000, 4, 512)},
    True: {"default": (100, 4, 128), "image": (100, 4, 128), "pom": (100, 4, 128), "grid1000": (300, 2, 256)},
}


def describe(case: str, quick: bool = False, views: int | None = None) -> str:
    """What ``case`` renders (``quick``: its smaller sizes; ``views``: that many views instead)."""
    grid, n, size = SIZES[bool(quick)][case]
    return _WHAT[case].format(grid=grid, views=views or n, size=size)


CASES = {c: describe(c) for c in _WHAT}


#: the orbit every standard case and benchmark views the scene from (``benchmarks/``, ``texrelief bench``)
ORBIT = {"elevation": 40.0, "distance": 3.2, "azimuth0": 20.0}


def standard_views(n: int, size: int = 256, device=None):
    """The benchmarks' ``n`` views (:data:`ORBIT`) at ``size x size``."""
    from .cameras import Cameras
    return Cameras.orbit(n, **ORBIT, width=size, height=size, device=device)


def _commit() -> str:
    """The git commit of this checkout (``TEXRELIEF_COMMIT`` where set: a copy without ``.git``,
    as the GPU machine gets, see ``benchmarks/gpu_check.sh``)."""
    if os.environ.get("TEXRELIEF_COMMIT"):
        return os.environ["TEXRELIEF_COMMIT"]
    try:
        here = os.path.dirname(os.path.abspath(__file__))
        out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=here,
                             timeout=10).stdout.strip()
        return out or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def _case(name: str, device, quick: bool, views: int | None = None):
    from .materials import Material
    from .scene import Parallax, Scene
    grid, n, size = SIZES[bool(quick)][name]
    kwargs = {"outputs": ()} if name == "image" else {}
    if name == "pom":
        scene = Scene(material=Material.preset("bricks", device=device), displace=False, grid=grid,
                      parallax=Parallax(mode="occlusion", layers=32))
    else:
        scene = Scene(material=Material.preset("stones", device=device), grid=grid)
    cams = standard_views(views or n, size, device)
    return scene, cams, kwargs


def run_bench(device="cpu", threads=None, compile=False, quick=False, rounds=5, cases=None, out=print,
              views: int | None = None) -> dict:
    """Time each case; returns ``{case: views_per_s}`` and prints a line per case (``views``: views
    per call instead of each case's own, e.g. a large batch on a GPU)."""
    import torch

    from ._checks import TexreliefError, usable_device
    from .render import render
    device = usable_device(device, "bench")
    if isinstance(rounds, bool) or not isinstance(rounds, int) or rounds < 1:
        raise TexreliefError(f"--rounds: expected a positive number, got {rounds!r}")
    if threads is not None and (isinstance(threads, bool) or not isinstance(threads, int) or threads < 1):
        raise TexreliefError(f"--threads: expected a positive number, got {threads!r}")
    if views is not None and (isinstance(views, bool) or not isinstance(views, int) or views < 1):
        raise TexreliefError(f"--views: expected a positive number, got {views!r}")
    unknown = [c for c in (cases or []) if c not in CASES]
    if unknown:
        raise TexreliefError(f"--case: unknown case {unknown[0]!r} (expected one of {', '.join(CASES)})")
    if threads:
        torch.set_num_threads(threads)

    def sync():
        if device.type == "cuda":
            torch.cuda.synchronize(device)
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else (platform.processor() or platform.machine())
    from ._compile import dynamic_threads
    from .allocator import is_tuned
    # compiled on a CPU, whether Inductor's loops are sized at run time (texrelief._compile): two runs
    # with and without TEXRELIEF_DYNAMIC_THREADS=0 say which is which
    loops = f" (CPU loops: dynamic threads {'on' if dynamic_threads() else 'off'})" \
        if compile and device.type == "cpu" else ""
    out(f"texrelief bench: device {device} ({name}), {torch.get_num_threads()} threads, torch {torch.__version__}, "
        f"commit {_commit()}, {'compiled' + loops if compile else 'eager'}{', quick' if quick else ''}, "
        f"allocator {'tuned' if is_tuned() else 'default'}")
    results = {}
    for case in cases or list(CASES):
        scene, cams, kwargs = _case(case, device, quick, views)
        render(scene, cams, compile=compile, **kwargs)  # warm-up (and compilation)
        sync()
        times = []
        for _ in range(rounds):
            t0 = time.perf_counter()
            render(scene, cams, compile=compile, **kwargs)
            sync()
            times.append(time.perf_counter() - t0)
        med = statistics.median(times)
        results[case] = len(cams) / med
        out(f"  {case:9s} {results[case]:9.1f} views/s  {1000 * med / len(cams):8.2f} ms/view   "
            f"({describe(case, quick, views)})")
    return results


def add_cli(sub) -> None:
    p = sub.add_parser("bench", help="print views/s of the standard cases (compare machines)",
                       description="Render the standard cases (" + "; ".join(f"{k}: {v}" for k, v in CASES.items())
                                   + ") and print views/s with device, threads, torch version and commit.")
    p.add_argument("--device", default="cpu")
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--compile", action="store_true", help="time the torch.compile path (after its compilation)")
    p.add_argument("--quick", action="store_true",
                   help="smaller cases, seconds instead of a minute (" + "; ".join(f"{k}: {describe(k, True)}" for k in CASES)
                   + ")")
    p.add_argument("--views", type=int, default=None, metavar="N",
                   help="views per call in every case instead of its own (a GPU wants large batches)")
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--case", action="append", choices=list(CASES), help="only these cases (repeatable)")
    p.set_defaults(func=_main)


def _main(args) -> int:
    from .cli import device_from_name
    run_bench(device_from_name(args.device), args.threads, args.compile, args.quick, args.rounds, args.case,
              views=args.views)
    return 0


if __name__ == "__main__":  # python -m texrelief.bench
    import sys

    from .cli import main
    sys.exit(main(["bench", *sys.argv[1:]]))
