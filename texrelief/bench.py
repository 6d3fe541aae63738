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

CASES = {
    "default": "stones, 100x100 displaced grid, normal map, AO, Phong; 16 views at 256x256",
    "image": "the default case returning the image alone (outputs=(), no label buffers); 16 views at 256x256",
    "pom": "bricks, flat, occlusion parallax, 32 layers; 16 views at 256x256",
    "grid1000": "stones, 1000x1000 displaced grid; 4 views at 512x512",
}
#: ``--quick``'s cases, as :data:`CASES` says them (the sizes :func:`_case` gives with ``quick``)
QUICK_CASES = {
    "default": "stones, 100x100 displaced grid, normal map, AO, Phong; 4 views at 128x128",
    "image": "the default case returning the image alone (outputs=(), no label buffers); 4 views at 128x128",
    "pom": "bricks, flat, occlusion parallax, 32 layers; 4 views at 128x128",
    "grid1000": "stones, 300x300 displaced grid (quick stand-in for the 1000x1000 one); 2 views at 256x256",
}


#: the orbit every standard case and benchmark views the scene from (``benchmarks/``, ``texrelief bench``)
ORBIT = {"elevation": 40.0, "distance": 3.2, "azimuth0": 20.0}


def standard_views(n: int, size: int = 256, device=None):
    """The benchmarks' ``n`` views (:data:`ORBIT`) at ``size x size``."""
    from .cameras import Cameras
    return Cameras.orbit(n, **ORBIT, width=size, height=size, device=device)


def _commit() -> str:
    try:
        here = os.path.dirname(os.path.abspath(__file__))
        out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=here,
                             timeout=10).stdout.strip()
        return out or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def _case(name: str, device, quick: bool):
    from .materials import Material
    from .scene import Parallax, Scene
    size, views = (128, 4) if quick else (256, 16)
    kwargs = {"outputs": ()} if name == "image" else {}
    if name in ("default", "image"):
        scene = Scene(material=Material.preset("stones", device=device))
    elif name == "pom":
        scene = Scene(material=Material.preset("bricks", device=device), displace=False,
                      parallax=Parallax(mode="occlusion", layers=32))
    else:
        scene = Scene(material=Material.preset("stones", device=device), grid=300 if quick else 1000)
        size, views = (256, 2) if quick else (512, 4)
    cams = standard_views(views, size, device)
    return scene, cams, kwargs


def run_bench(device="cpu", threads=None, compile=False, quick=False, rounds=5, cases=None, out=print) -> dict:
    """Time each case; returns ``{case: views_per_s}`` and prints a line per case."""
    import torch

    from ._checks import TexreliefError, usable_device
    from .render import render
    device = usable_device(device, "bench")
    if isinstance(rounds, bool) or not isinstance(rounds, int) or rounds < 1:
        raise TexreliefError(f"--rounds: expected a positive number, got {rounds!r}")
    if threads is not None and (isinstance(threads, bool) or not isinstance(threads, int) or threads < 1):
        raise TexreliefError(f"--threads: expected a positive number, got {threads!r}")
    unknown = [c for c in (cases or []) if c not in CASES]
    if unknown:
        raise TexreliefError(f"--case: unknown case {unknown[0]!r} (expected one of {', '.join(CASES)})")
    if threads:
        torch.set_num_threads(threads)

    def sync():
        if device.type == "cuda":
            torch.cuda.synchronize(device)
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else (platform.processor() or platform.machine())
    from .allocator import is_tuned
    out(f"texrelief bench: device {device} ({name}), {torch.get_num_threads()} threads, torch {torch.__version__}, "
        f"commit {_commit()}, {'compiled' if compile else 'eager'}{', quick' if quick else ''}, "
        f"allocator {'tuned' if is_tuned() else 'default'}")
    results = {}
    for case in cases or list(CASES):
        scene, cams, kwargs = _case(case, device, quick)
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
            f"({(QUICK_CASES if quick else CASES)[case]})")
    return results


def add_cli(sub) -> None:
    p = sub.add_parser("bench", help="print views/s of the standard cases (compare machines)",
                       description="Render the standard cases (" + "; ".join(f"{k}: {v}" for k, v in CASES.items())
                                   + ") and print views/s with device, threads, torch version and commit.")
    p.add_argument("--device", default="cpu")
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--compile", action="store_true", help="time the torch.compile path (after its compilation)")
    p.add_argument("--quick", action="store_true",
                   help="smaller cases, seconds instead of a minute (" + "; ".join(f"{k}: {v}" for k, v in QUICK_CASES.items())
                   + ")")
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--case", action="append", choices=list(CASES), help="only these cases (repeatable)")
    p.set_defaults(func=_main)


def _main(args) -> int:
    from .cli import device_from_name
    run_bench(device_from_name(args.device), args.threads, args.compile, args.quick, args.rounds, args.case)
    return 0


if __name__ == "__main__":  # python -m texrelief.bench
    import sys

    from .cli import main
    sys.exit(main(["bench", *sys.argv[1:]]))
