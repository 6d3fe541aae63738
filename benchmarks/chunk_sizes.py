"""A/B of the sizes a render is cut into, on any device (a tuning aid, not a benchmark): the default
scene rendered with each variant in turn, interleaved, ms per view (median of the rounds) and each
against the defaults, after checking that every variant draws the same image (and saying so
where one does not).

    python benchmarks/chunk_sizes.py                                 # CPU, 16 views
    python benchmarks/chunk_sizes.py --device cuda --views 256       # (benchmarks/gpu_check.sh)

On a CPU the variants are the rasterizer's candidate chunk (raster._candidate_chunk, the
(triangle, pixel) pairs one dense call tests) 4x, its triangle blocks (raster._triangles_per_block)
2x, the views' chunks (render.PIXELS_PER_CHUNK) 2x and all three: the defaults keep a call's
working set in cache (16 views, two threads: x1.006, x1.000, x1.315, x1.325).

On CUDA every call of the rasterizer is a few dozen kernels whatever its size, so its sizes are
larger there (2026-12-25: chunks of 2**24 pixels, 2**22 candidates, blocks of 2**23 triangles,
rare classes folded below 2**19 candidates, raster.MIN_DENSE_CANDIDATES_CUDA): a 256-view call
of the default scene is 3,368 ATen operations, 29,201 with the sizes before (counted on
tests/fake_cuda.py's emulated GPU). The variants there: those sizes before ("2026-12-23 sizes",
untimed on a GPU when replaced), and the views' chunks, the candidate chunk and the folding
threshold each a quarter of the defaults (whether the defaults went further than pays).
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
#: the attributes a variant replaces (module, name): restored after each render
PATCHED = [(raster, "_candidate_chunk"), (raster, "_fold_thresholds"), (raster, "_triangles_per_block"),
           (render_mod, "_triangles_per_block"), (render_mod, "PIXELS_PER_CHUNK"),
           (render_mod, "PIXELS_PER_CHUNK_CUDA")]


@contextlib.contextmanager
def patched(candidates: float = 1, blocks: float = 1, chunks: float = 1, fold: float = 1, before: bool = False):
    """The render's sizes times these factors (or, ``before``, the CUDA sizes of 2026-12-23),
    restored after."""
    saved = [getattr(m, n) for m, n in PATCHED]
    cand, folds, tpb = saved[:3]
    try:
        if before:  # the CPU's candidate chunk and folding everywhere, 2**20 triangles and 2**22 pixels on CUDA
            raster._candidate_chunk = lambda zbuf, large=False: raster.CANDIDATE_CHUNK
            raster._fold_thresholds = lambda device, pixels: (raster.MIN_DENSE_CANDIDATES,
                                                              raster.ROOMY_FOLD_CANDIDATES)
            raster._triangles_per_block = render_mod._triangles_per_block = \
                lambda d: tpb(d) if torch.device(d).type == "cpu" else 1 << 20
            render_mod.PIXELS_PER_CHUNK_CUDA = 1 << 22
        else:
            raster._candidate_chunk = lambda zbuf, large=False: max(1, int(cand(zbuf, large) * candidates))
            raster._fold_thresholds = lambda device, pixels: tuple(max(1, int(x * fold))
                                                                   for x in folds(device, pixels))
            raster._triangles_per_block = render_mod._triangles_per_block = lambda d: max(1, int(tpb(d) * blocks))
            render_mod.PIXELS_PER_CHUNK = max(1, int(saved[4] * chunks))
            render_mod.PIXELS_PER_CHUNK_CUDA = max(1, int(saved[5] * chunks))
        yield
    finally:
        for (m, n), v in zip(PATCHED, saved):
            setattr(m, n, v)


VARIANTS_CPU = {"defaults": {}, "candidates x4": {"candidates": 4}, "triangle blocks x2": {"blocks": 2},
                "view chunks x2": {"chunks": 2}, "all three": {"candidates": 4, "blocks": 2, "chunks": 2}}
VARIANTS_CUDA = {"defaults": {}, "2026-12-23 sizes": {"before": True}, "view chunks /4": {"chunks": 0.25},
                 "candidates /4": {"candidates": 0.25}, "fold threshold /4": {"fold": 0.25}}


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--views", type=int, default=16)
    ap.add_argument("--rounds", type=int, default=7)
    args = ap.parse_args()
    dev = torch.device(args.device)
    variants = VARIANTS_CPU if dev.type == "cpu" else VARIANTS_CUDA
    scene = tr.Scene(material=tr.Material.preset("stones", device=dev))
    cams = standard_views(args.views, 256, dev)

    def sync():
        if dev.type == "cuda":
            torch.cuda.synchronize(dev)

    def run(name):
        with patched(**variants[name]):
            sync()
            t0 = time.perf_counter()
            out = tr.render(scene, cams)
            sync()
            return time.perf_counter() - t0, out.rgb
    ref = None
    for name in variants:  # warm-up, and the same image whatever the sizes (the z-buffer's minimum is exact)
        rgb = run(name)[1]
        ref = rgb if ref is None else ref
        if not torch.equal(rgb, ref):  # (said, and timed anyway: the check's minutes are few)
            print(f"chunk_sizes.py: {name}: a different image (max difference "
                  f"{(rgb.double() - ref.double()).abs().max().item():.3g})")
    times = {name: [] for name in variants}
    for _ in range(args.rounds):
        for name in variants:
            times[name].append(run(name)[0])
    base = statistics.median(times["defaults"])
    print(f"chunk sizes on {dev}, {args.views} views at 256x256, {args.rounds} rounds, torch {torch.__version__}, "
          f"{torch.get_num_threads()} threads:")
    for name in variants:
        med = statistics.median(times[name])
        print(f"  {name:20s} {1000 * med / args.views:8.3f} ms/view  {args.views / med:9.1f} views/s  x{med / base:.3f}")


if __name__ == "__main__":
    main()
