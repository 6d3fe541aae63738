"""What batching can pay on this machine: ms per view against views per call, and the fixed cost
of a call (not a benchmark; a plot for target 6 of issue 3).

    python benchmarks/batch_curve.py                          # eager and compiled, 1 and 2 threads
    python benchmarks/batch_curve.py --threads 1 --no-compile --rounds 9
    python benchmarks/batch_curve.py --out docs/batching.png  # the plot (needs matplotlib)

Renders the default scene (stones, 100x100 displaced grid, 256x256, every buffer) with 1, 2, 4,
8, 16 and 32 views a call, each batch size once per round, round after round (so every size meets
the same noise), and fits the median time of a call to ``t(B) = a + b B`` (least squares of the time
per view, ``a / B + b``): ``a`` is what a call
costs whatever its size (tens of thousands of small tensor operations on a few rows: per-op
dispatch, Dynamo's guards when compiled), ``b`` what each view adds. Per view that is
``a / B + b``, so 32 views in one call beat 32 calls of one view by at most

    (a + b) / (a / 32 + b),

which reaches target 6's 3x only where ``a >= 2.2 b``: a call's fixed cost must be more than
twice a view's own work. On these CPUs a view's work is what the issue's arithmetic lower bound
says it must be, within 2x (compiled) to 4x (eager), and making a single view cheaper (a smaller
``a``) lowers this ratio: it is a measure of the fixed cost, not of speed. A GPU, where a single
view leaves most of the chip idle, is where batching pays many times over.

Prints, for each variant (eager / compiled, threads): the medians, the fit, the ratio the fit
predicts, the ratio measured (one view a call against 32), and the largest ``b`` that would meet
3x at this ``a``. With ``--out`` it draws ms per view against views per call, the fitted
``a / B + b`` and, at 32 views, the per-view time target 6 asks for (a third of one view's);
``--json`` saves the numbers.
"""
import argparse
import json
import os
import platform
import statistics
import sys

import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import texrelief as tr  # noqa: E402
from interleave import interleaved  # noqa: E402
from texrelief.allocator import tune_allocator_unless_disabled  # noqa: E402
from texrelief.bench import _commit, standard_views  # noqa: E402

SIZES = (1, 2, 4, 8, 16, 32)
#: issue 3's arithmetic lower bound for a view of this scene on one core (rasterize ~1 ms,
#: G-buffer interpolation ~1.3, shading with 4 map fetches ~1.4)
LOWER_BOUND_MS = 3.6


def cpu_name() -> str:
    """The CPU's model name (``/proc/cpuinfo``), else the platform's machine type."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.machine()


def fit_line(xs, ys) -> tuple:
    """Least-squares ``(a, b)`` of ``y = a + b x``."""
    n = len(xs)
    mx, my = sum(xs) / n, sum(ys) / n
    sxx = sum((x - mx) ** 2 for x in xs)
    if sxx == 0:
        raise ValueError("fit_line: at least two distinct x are needed")
    b = sum((x - mx) * (y - my) for x, y in zip(xs, ys)) / sxx
    return my - b * mx, b


def batching_bound(a: float, b: float, views: int = 32) -> float:
    """Per-view speed-up of ``views`` views in one call over ``views`` calls of one, for calls
    costing ``a + b B``."""
    return (a + b) / (a / views + b)


def largest_b(a: float, ratio: float = 3.0, views: int = 32) -> float:
    """The largest per-view cost ``b`` for which :func:`batching_bound` reaches ``ratio`` at ``a``."""
    return a * (1 - ratio / views) / (ratio - 1)


def measure(compile_: bool, threads: int, rounds: int, sizes=SIZES) -> dict:
    """``{B: [seconds of each round's call]}`` of the default scene, ``B`` views a call."""
    torch.set_num_threads(threads)
    scene = tr.Scene(material=tr.Material.preset("stones"))
    cams = {bsz: standard_views(bsz) for bsz in sizes}
    calls = {bsz: (lambda c=c: tr.render(scene, c, compile=compile_)) for bsz, c in cams.items()}
    for fn in calls.values():  # warm-up (compiled: every size compiles or reuses its variants now)
        fn()
    return interleaved(calls, rounds)


def summary(times: dict, views: int = 32) -> dict:
    sizes = sorted(times)
    med = {bsz: 1000 * statistics.median(times[bsz]) for bsz in sizes}
    # fitted per view, a / B + b against 1 / B: every size weighs alike (a fit of the calls' times
    # would follow the large batches and miss the single view, the side target 6 compares with)
    b, a = fit_line([1 / s for s in sizes], [med[s] / s for s in sizes])  # (intercept b, slope a)
    out = {"ms_per_call": med, "a_ms": a, "b_ms": b, "fit_ratio": batching_bound(a, b, views),
           "b_for_3x_ms": largest_b(a, 3.0, views)}
    if 1 in med and views in med:
        out["measured_ratio"] = med[1] / (med[views] / views)
    return out


def plot(results: dict, path: str, title: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(7.5, 4.8), dpi=110)
    for (label, r), colour in zip(results.items(), ("C0", "C1", "C2", "C3", "C4", "C5")):
        sizes = sorted(int(s) for s in r["ms_per_call"])
        per = [r["ms_per_call"][s] / s for s in sizes]
        ax.plot(sizes, per, "o", color=colour, label=f"{label}: a = {r['a_ms']:.1f} ms, b = {r['b_ms']:.1f} ms, "
                                                     f"32 vs 1: {r.get('measured_ratio', float('nan')):.2f}x "
                                                     f"(fit {r['fit_ratio']:.2f}x)")
        xs = [1 + i * 0.25 for i in range(int((sizes[-1] - 1) / 0.25) + 1)]
        ax.plot(xs, [r["a_ms"] / x + r["b_ms"] for x in xs], "-", color=colour, lw=1)
        if 1 in sizes:
            ax.plot([sizes[-1]], [per[0] / 3], "v", color=colour, ms=9, mfc="none")
    ax.axhline(LOWER_BOUND_MS, color="0.5", ls="--", lw=1)
    ax.text(1, LOWER_BOUND_MS + 0.2, f"issue 3's arithmetic lower bound, one core: {LOWER_BOUND_MS} ms per view",
            fontsize=7, color="0.35")
    ax.set_xscale("log", base=2)
    ax.set_xticks(SIZES, [str(s) for s in SIZES])
    ax.set_ylim(bottom=0)
    ax.set_xlabel("views per call (B)")
    ax.set_ylabel("ms per view")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7, loc="upper right")
    ax.text(0.01, 0.02, "dots: measured medians; lines: a / B + b fitted; open triangles: what target 6 "
                        "asks at 32 views (a third of one view's time)", transform=ax.transAxes, fontsize=6.5)
    fig.tight_layout()
    tmp = path + ".tmp.png"
    fig.savefig(tmp)
    plt.close(fig)
    os.replace(tmp, path)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--threads", default="1,2", help="comma-separated thread counts (default 1,2)")
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--no-compile", action="store_true", help="eager only")
    ap.add_argument("--out", metavar="PNG", help="draw the plot here (needs matplotlib)")
    ap.add_argument("--json", metavar="FILE", help="save the medians and fits here")
    args = ap.parse_args()
    try:
        threads = [int(t) for t in args.threads.split(",")]
    except ValueError:
        sys.exit(f"batch_curve.py: --threads {args.threads!r} is not a comma-separated list of integers")
    if not threads or min(threads) < 1 or args.rounds < 1:
        sys.exit("batch_curve.py: --threads and --rounds must be at least 1")
    if args.out:
        try:
            import matplotlib  # noqa: F401 - checked before the renders, not after
        except ModuleNotFoundError:
            sys.exit("batch_curve.py: --out needs matplotlib (pip install 'texrelief[plots]')")
    for flag, path in (("--out", args.out), ("--json", args.json)):  # checked before the renders, not after
        folder = os.path.dirname(os.path.abspath(path)) if path else None
        if folder and not (os.path.isdir(folder) and os.access(folder, os.W_OK)):
            sys.exit(f"batch_curve.py: {flag} {path}: folder {folder} does not exist or is not writable")
    tune_allocator_unless_disabled()  # as the benchmarks do
    results = {}
    for compile_ in (False,) if args.no_compile else (False, True):
        for t in threads:
            label = f"{'compiled' if compile_ else 'eager'}, {t} thread{'s' if t > 1 else ''}"
            print(f"{label}: warming up and timing {args.rounds} rounds...", file=sys.stderr)
            r = results[label] = summary(measure(compile_, t, args.rounds))
            print(f"{label}: ms per call " + "  ".join(f"B={s}: {v:.1f}" for s, v in r["ms_per_call"].items()))
            print(f"  fit t(B) = {r['a_ms']:.2f} + {r['b_ms']:.2f} B ms; 32 views in one call vs 32 calls: "
                  f"{r.get('measured_ratio', float('nan')):.2f}x measured, {r['fit_ratio']:.2f}x fitted; "
                  f"3x would need b <= {r['b_for_3x_ms']:.2f} ms at this a", flush=True)
    title = (f"default scene, 256x256, every buffer; {cpu_name()} ({os.cpu_count()} cores), torch "
             f"{torch.__version__}, commit {_commit()}")
    if args.json:
        with open(args.json + ".tmp", "w") as f:
            json.dump({"title": title, "results": results}, f, indent=2)
        os.replace(args.json + ".tmp", args.json)
    if args.out:
        plot(results, args.out, title)
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
