"""A/B of the sizes a render is cut into, on any device (a tuning aid, not a benchmark): the default
scene rendered with each variant in turn, interleaved, ms per view (median of the rounds) and each
against the defaults, after checking that every variant draws the same image (and saying so
where one does not).

    python benchmarks/chunk_sizes.py                                 # CPU, 16 views
    python benchmarks/chunk_sizes.py --device cuda --views 256       # (benchmarks/gpu_check.sh)

Variants: the rasterizer's candidate chunk (raster.CANDIDATE_CHUNK / CANDIDATE_CHUNK_CUDA, the
(triangle, pixel) pairs one dense call tests) 4x; its triangle blocks (raster._triangles_per_block)
2x; the views' chunks (render.PIXELS_PER_CHUNK_CUDA, or PIXELS_PER_CHUNK on a CPU) 2x; all three.
On CUDA every call of the rasterizer is a few dozen kernels whatever its size, so fewer, larger
ones may pay: a 256-view call of the default scene is 29,298 ATen operations with the defaults,
23,450 / 22,468 / 24,927 with each variant and 14,401 with all three (counted on
tests/fake_cuda.py's emulated GPU). On a CPU the defaults keep a call's working set in cache (16
views, two threads: x1.006, x1.000, x1.315, x1.325).
"""
import argparse
import contextlib
import os
import statistics
import sys
import time

import torch

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
import texrelief as tr  # noqa: E402
from texrelief import raster  # noqa: E402
from texrelief.bench import standard_views  # noqa: E402

render_mod = sys.modules["texrelief.render"]  # (texrelief.render, the attribute, is the function)


@contextlib.contextmanager
def patched(candidates: int = 1, blocks: int = 1, chunks: int = 1):
    """The render's sizes times these factors, restored after."""
    saved = (raster.CANDIDATE_CHUNK, raster.CANDIDATE_CHUNK_CUDA, raster._triangles_per_block,
             render_mod._triangles_per_block, render_mod.PIXELS_PER_CHUNK, render_mod.PIXELS_PER_CHUNK_CUDA)
    tpb = raster._triangles_per_block
    try:
        raster.CANDIDATE_CHUNK, raster.CANDIDATE_CHUNK_CUDA = saved[0] * candidates, saved[1] * candidates
        raster._triangles_per_block = render_mod._triangles_per_block = lambda d: tpb(d) * blocks
        render_mod.PIXELS_PER_CHUNK = saved[4] * chunks
        render_mod.PIXELS_PER_CHUNK_CUDA = saved[5] * chunks
        yield
    finally:
        (raster.CANDIDATE_CHUNK, raster.CANDIDATE_CHUNK_CUDA, raster._triangles_per_block,
         render_mod._triangles_per_block, render_mod.PIXELS_PER_CHUNK, render_mod.PIXELS_PER_CHUNK_CUDA) = saved


VARIANTS = {"defaults": {}, "candidates x4": {"candidates": 4}, "triangle blocks x2": {"blocks": 2},
            "view chunks x2": {"chunks": 2}, "all three": {"candidates": 4, "blocks": 2, "chunks": 2}}


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--views", type=int, default=16)
    ap.add_argument("--rounds", type=int, default=7)
    args = ap.parse_args()
    dev = torch.device(args.device)
    scene = tr.Scene(material=tr.Material.preset("stones", device=dev))
    cams = standard_views(args.views, 256, dev)

    def sync():
        if dev.type == "cuda":
            torch.cuda.synchronize(dev)

    def run(name):
        with patched(**VARIANTS[name]):
            sync()
            t0 = time.perf_counter()
            out = tr.render(scene, cams)
            sync()
            return time.perf_counter() - t0, out.rgb
    ref = None
    for name in VARIANTS:  # warm-up, and the same image whatever the sizes (the z-buffer's minimum is exact)
        rgb = run(name)[1]
        ref = rgb if ref is None else ref
        if not torch.equal(rgb, ref):  # (said, and timed anyway: the check's minutes are few)
            print(f"chunk_sizes.py: {name}: a different image (max difference "
                  f"{(rgb.double() - ref.double()).abs().max().item():.3g})")
    times = {name: [] for name in VARIANTS}
    for _ in range(args.rounds):
        for name in VARIANTS:
            times[name].append(run(name)[0])
    base = statistics.median(times["defaults"])
    print(f"chunk sizes on {dev}, {args.views} views at 256x256, {args.rounds} rounds, torch {torch.__version__}, "
          f"{torch.get_num_threads()} threads:")
    for name in VARIANTS:
        med = statistics.median(times[name])
        print(f"  {name:20s} {1000 * med / args.views:8.3f} ms/view  {args.views / med:9.1f} views/s  x{med / base:.3f}")


if __name__ == "__main__":
    main()
