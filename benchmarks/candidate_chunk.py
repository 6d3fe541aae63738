"""A/B of the rasterizer's candidate chunk (raster.CANDIDATE_CHUNK, the (triangle, pixel) pairs
tested in one dense call) on any device: the default scene rendered with each size in turn,
interleaved, ms per view (median of the rounds) and each size against the first.

    python benchmarks/candidate_chunk.py                                 # CPU, 16 views
    python benchmarks/candidate_chunk.py --device cuda --views 256       # (benchmarks/gpu_check.sh)

On CUDA each dense call is a few dozen kernels whatever its size: at 256 views a call, a render
issues ~29,300 ATen operations with chunks of 2^18 candidates, ~23,500 with 2^20 and ~23,200 with
2^22 (counted on tests/fake_cuda.py's emulated GPU), so larger chunks may pay there; on a CPU 2^18
keeps a call's candidates in cache. Not a benchmark (no saved baseline): a tuning aid.
"""
import argparse
import os
import statistics
import sys
import time

import torch

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
import texrelief as tr  # noqa: E402
from texrelief import raster  # noqa: E402
from texrelief.bench import standard_views  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--views", type=int, default=16)
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--sizes", default="18,20,22", help="log2 of the chunk sizes, the first the reference")
    args = ap.parse_args()
    dev = torch.device(args.device)
    sizes = [1 << int(s) for s in args.sizes.split(",")]
    scene = tr.Scene(material=tr.Material.preset("stones", device=dev))
    cams = standard_views(args.views, 256, dev)
    default = raster._draw_classes.__defaults__

    def run(size):
        raster._draw_classes.__defaults__ = (size,)
        try:
            if dev.type == "cuda":
                torch.cuda.synchronize(dev)
            t0 = time.perf_counter()
            out = tr.render(scene, cams)
            if dev.type == "cuda":
                torch.cuda.synchronize(dev)
            return time.perf_counter() - t0, out.rgb
        finally:
            raster._draw_classes.__defaults__ = default
    ref = None
    for s in sizes:  # warm-up, and the same image whatever the size (the z-buffer's minimum is exact)
        _, rgb = run(s)
        ref = rgb if ref is None else ref
        if not torch.equal(rgb, ref):
            sys.exit(f"candidate chunk {s}: a different image")
    times = {s: [] for s in sizes}
    for _ in range(args.rounds):
        for s in sizes:
            times[s].append(run(s)[0])
    base = statistics.median(times[sizes[0]])
    print(f"candidate chunk on {dev}, {args.views} views at 256x256, {args.rounds} rounds, torch {torch.__version__}, "
          f"{torch.get_num_threads()} threads:")
    for s in sizes:
        med = statistics.median(times[s])
        print(f"  2^{s.bit_length() - 1:<3d} {1000 * med / args.views:8.3f} ms/view  x{med / base:.3f}")


if __name__ == "__main__":
    main()
