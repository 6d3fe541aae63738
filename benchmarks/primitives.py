"""The torch CPU primitives the renderer's hot path was designed around, timed (a profiling aid).

    python benchmarks/primitives.py [--threads 1] [--n 447327] [--compile]

Prints the median time of each op on ``n`` float32 elements (default: the drawn pixels of 16
default views) so the choices in raster.py / gbuffer.py / render.py can be re-checked on a new
machine or torch release: ``torch.where`` against an add and ``lerp``, advanced indexing against
``index_select``, gathers of a planar ``(N, C)`` view, ``nonzero`` of bools and bytes,
``torch.stack(..., -1)`` against column writes. ``--compile`` adds the same small expression
compiled with a bool, a byte and a float result (Inductor's CPU bool stores are the slow one).
"""
import argparse
import statistics
import time

import torch


def ms(fn, rounds=20):
    fn()
    times = []
    for _ in range(rounds):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times) * 1000


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--n", type=int, default=447327)
    ap.add_argument("--compile", action="store_true", help="also time compiled bool / byte / float results")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    n = args.n
    g = torch.Generator().manual_seed(0)
    a, b = torch.randn(n, generator=g), torch.randn(n, generator=g)
    m = torch.rand(n, generator=g) > 0.5
    mf = m.float()
    idx = torch.randperm(n, generator=g)
    table = torch.randn(16, 9, generator=g)
    view = torch.randint(0, 16, (n,), generator=g).sort().values
    planar = torch.randn(3, n, generator=g).t()  # (N, 3) view of (3, N) storage
    rows = torch.randn(n, 3, generator=g)  # (N, 3) stored point by point
    keep = (torch.rand(n, generator=g) > 0.1).nonzero()[:, 0]
    grid = torch.empty(n, 2)

    def columns():
        grid[:, 0] = a
        grid[:, 1] = b

    cases = [
        ("a + b", lambda: a + b),
        ("torch.where(m, a, b)", lambda: torch.where(m, a, b)),
        ("torch.lerp(b, a, m.float())", lambda: torch.lerp(b, a, mf)),
        ("table[view]  (16 x 9 table)", lambda: table[view]),
        ("table.index_select(0, view)", lambda: table.index_select(0, view)),
        ("planar (N, 3) .index_select(0, keep)", lambda: planar.index_select(0, keep)),
        ("planar (N, 3) .t().index_select(1, keep)", lambda: planar.t().index_select(1, keep).t()),
        ("planar (N, 3) * planar", lambda: planar * planar),
        ("point-by-point (N, 3) .sum(-1)", lambda: rows.sum(-1)),
        ("planar (N, 3) .sum(-1)", lambda: planar.sum(-1)),
        ("a[idx]  (1-D gather)", lambda: a[idx]),
        ("m.nonzero()  (bools)", lambda: m.nonzero()),
        ("m.view(uint8).nonzero()", lambda: m.view(torch.uint8).nonzero()),
        ("m.sum()  (bools)", lambda: m.sum()),
        ("torch.stack([a, b], -1)", lambda: torch.stack([a, b], -1)),
        ("column writes into (N, 2)", columns),
    ]
    if args.compile:
        exprs = [("(a + 1) > 0  -> bool", lambda x: (x + 1) > 0),
                 ("(a + 1) > 0  -> bool .to(uint8)", lambda x: ((x + 1) > 0).to(torch.uint8)),
                 ("(a + 1) > 0  -> .to(float) .to(uint8)", lambda x: ((x + 1) > 0).to(x.dtype).to(torch.uint8)),
                 ("(a + 1) > 0  -> .to(float)", lambda x: ((x + 1) > 0).to(x.dtype))]
        for name, f in exprs:
            cf = torch.compile(f, dynamic=True)
            cases += [(f"eager    {name}", lambda f=f: f(a)), (f"compiled {name}", lambda cf=cf: cf(a))]
    print(f"torch {torch.__version__}, {torch.get_num_threads()} thread(s), n = {n}")
    for name, fn in cases:
        print(f"  {name:44s} {ms(fn):8.3f} ms")


if __name__ == "__main__":
    main()
