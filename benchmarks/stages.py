"""Where a render's time goes: ms per view of each stage (not a benchmark; a profiling aid).

    python benchmarks/stages.py                      # default scene, 16 views at 256x256, 1 thread
    python benchmarks/stages.py --grid 1000 --size 512 --views 4 --threads 2 --compile

Stages, timed separately on one chunk holding every view (median of 5 after a warm-up):
``prep`` (padded maps, heightfield), ``raster`` (z-buffer), ``surface`` (G-buffer of the drawn
pixels), ``shade`` (parallax, map fetches, Phong), ``assemble`` (images); then ``render`` as a whole
(chunked as render() chunks). The raster line is split into the lattice cull (``_quad_keep``, fine grids),
the per-triangle classes (``_grid_classes`` / ``_classes_at``),
the per-triangle set-up (with the number of triangles that reach it) and the dense candidate tests.
Compiled, it ends with the number of calls of each compiled function in one render. The allocator is
tuned as in the benchmarks (``TEXRELIEF_TUNE_ALLOCATOR=0``: glibc's malloc as it is).
"""
import argparse
import statistics
import time

import torch

from texrelief import Material, Parallax, Scene, render
from texrelief import raster as R
from texrelief._compile import compiling
from texrelief.allocator import tune_allocator_unless_disabled
from texrelief.bench import standard_views
from texrelief.gbuffer import grid_surface
from texrelief.render import _assemble, _Prepared, _flush_denormals, shade


def median_ms(fn, views, rounds=5):
    fn()
    times = []
    for _ in range(rounds):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times) * 1000 / views, out


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--grid", type=int, default=100)
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--views", type=int, default=16)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--parallax", default="none", help="parallax mode (on the flat bricks preset)")
    ap.add_argument("--compile", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    tune_allocator_unless_disabled()  # as the benchmarks do: freed buffers kept, no page faults counted in
    if args.parallax == "none":
        scene = Scene(material=Material.preset("stones"), grid=args.grid)
    else:
        scene = Scene(material=Material.preset("bricks"), grid=args.grid, displace=False,
                      parallax=Parallax(mode=args.parallax, layers=32))
    cams = standard_views(args.views, args.size)
    nv = args.views
    sl = slice(0, nv)
    cpu = torch.device("cpu")
    split = {"keep": 0.0, "classes": 0.0, "setup": 0.0, "dense": 0.0, "triangles": 0}

    def timed(name, fn):
        def wrapper(*a, **k):
            t0 = time.perf_counter()
            out = fn(*a, **k)
            split[name] += time.perf_counter() - t0
            if name == "setup":  # _setup's corner records (7, T), or _setup_sorted's triangle list (T,)
                split["triangles"] += a[0].shape[1] if fn.__name__ == "_setup" else a[1].shape[0]
            return out
        wrapper.eager = getattr(fn, "eager", fn)  # calls through .eager (from other timed parts) are not counted twice
        return wrapper

    with _flush_denormals(), compiling(args.compile):
        t, prep = median_ms(lambda: _Prepared(scene, cpu, torch.float32), nv)
        print(f"prep      {t:8.2f} ms/view")
        t, z = median_ms(lambda: R.rasterize_grid(prep.hf, cams), nv)
        print(f"raster    {t:8.2f} ms/view")
        parts = {"_quad_keep": "keep", "_grid_classes": "classes", "_classes_at": "classes", "_setup": "setup",
                 "_setup_sorted": "setup", "_dense_keys": "dense"}
        saved = {f: getattr(R, f) for f in parts}
        for f, k in parts.items():
            setattr(R, f, timed(k, saved[f]))
        try:
            R.rasterize_grid(prep.hf, cams)  # compiled: the wrappers are new globals, so this recompiles
            split.update(dict.fromkeys(split, 0))
            R.rasterize_grid(prep.hf, cams)  # one more pass, timing its parts
        finally:
            for f in parts:
                setattr(R, f, saved[f])
        print(f"  cull {split['keep'] * 1000 / nv:8.2f}   classes {split['classes'] * 1000 / nv:8.2f}   "
              f"set-up {split['setup'] * 1000 / nv:8.2f} ({split['triangles'] / nv:.0f} triangles per view)   "
              f"dense candidates {split['dense'] * 1000 / nv:8.2f}   (one pass)")
        derivatives = scene.filtering != "bilinear"
        t, surf = median_ms(lambda: grid_surface(prep.hf, prep.vnormals, cams, z, derivatives=derivatives), nv)
        print(f"surface   {t:8.2f} ms/view   ({surf.index.numel() / nv:.0f} drawn pixels per view)")
        t, out = median_ms(lambda: shade(scene, prep, cams, surf, sl), nv)
        print(f"shade     {t:8.2f} ms/view")
        t, _ = median_ms(lambda: _assemble(scene, [surf, out], None), nv)
        print(f"assemble  {t:8.2f} ms/view")
    t, _ = median_ms(lambda: render(scene, cams, compile=args.compile), nv)
    print(f"render    {t:8.2f} ms/view   ({'compiled' if args.compile else 'eager'}, {args.threads} thread(s))")
    if args.compile:
        print(f"  compiled calls per render: {compiled_calls(lambda: render(scene, cams, compile=True))}")


def compiled_calls(fn) -> str:
    """The calls of each compiled function while ``fn()`` runs (compiled already): each costs
    Dynamo's fixed overhead (guards, wrappers; 60-100 us on these CPUs) besides its kernels."""
    from texrelief import _compile
    counts = {}
    saved = dict(_compile._compiled)

    def counting(f, c):
        def call(*a, **k):
            counts[f.__name__] = counts.get(f.__name__, 0) + 1
            return c(*a, **k)
        return call
    for f, c in saved.items():
        _compile._compiled[f] = counting(f, c)
    try:
        fn()
    finally:
        _compile._compiled.update(saved)
    parts = sorted(counts.items(), key=lambda kv: -kv[1])
    return f"{sum(counts.values())} (" + ", ".join(f"{k} {v}" for k, v in parts) + ")"


if __name__ == "__main__":
    main()
