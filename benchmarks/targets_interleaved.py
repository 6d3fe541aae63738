"""Issue 3's ratio targets, each pair of cases timed in turn in one process (not a benchmark; a ratio aid).

    python benchmarks/targets_interleaved.py                      # eager and compiled, 1 thread, 9 rounds
    python benchmarks/targets_interleaved.py --threads 2 --rounds 15
    python benchmarks/targets_interleaved.py --no-compile --target 6

Two targets of issue 3 are ratios of two renders:

- **target 2**: 32-layer ``occlusion`` parallax costs at most 2x the same scene without parallax
  (flat bricks, 16 views at 256x256, as ``test_parallax`` in ``test_render_bench.py``); the adaptive
  variant (32 layers at grazing angles down to 8 seen from above) is shown too;
- **target 6**: 32 views in one call are at least 3x faster per view than 32 calls of one view
  (the default scene, 256x256, as ``test_batching_pays``).

The benchmark suite times each case in its own benchmark, one after the other, and on a shared
machine the load changes between them (a ratio came out 1.6x in one run and 2.0x in another an
hour apart). Here each case renders once per round, round after round, so both sides of a ratio
meet the same noise. Prints each case's median ms per view, then for each ratio the median over
the rounds of that round's ratio, with the lowest and highest round.
"""
import argparse
import os
import statistics
import sys

import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import texrelief as tr  # noqa: E402
from interleave import interleaved  # noqa: E402
from texrelief.allocator import tune_allocator_unless_disabled  # noqa: E402
from texrelief.bench import standard_views as orbit  # noqa: E402


def cases(target: str, compile_: bool) -> tuple:
    """``({name: (fn, views)}, [(target, numerator, denominator, line, 'max' | 'min')])``."""
    tag = " compiled" if compile_ else " eager"
    calls, ratios = {}, []
    if target in ("2", "all"):
        bricks = tr.Material.preset("bricks")
        c16 = orbit(16)
        for mode, par in (("none", tr.Parallax(mode="none")), ("occlusion", tr.Parallax(mode="occlusion", layers=32)),
                          ("adaptive", tr.Parallax(mode="occlusion", layers=32, min_layers=8))):
            scene = tr.Scene(material=bricks, displace=False, parallax=par)
            calls[mode + tag] = ((lambda s=scene: tr.render(s, c16, compile=compile_)), 16)
        ratios += [("2", "occlusion" + tag, "none" + tag, 2.0, "max"),
                   ("2", "adaptive" + tag, "none" + tag, 2.0, "max")]
    if target in ("6", "all"):
        scene = tr.Scene(material=tr.Material.preset("stones"))
        c32 = orbit(32)
        views = [c32[i] for i in range(32)]
        calls["32 views, one call" + tag] = ((lambda: tr.render(scene, c32, compile=compile_)), 32)
        calls["32 calls of one view" + tag] = ((lambda: [tr.render(scene, c, compile=compile_) for c in views]), 32)
        ratios.append(("6", "32 calls of one view" + tag, "32 views, one call" + tag, 3.0, "min"))
    return calls, ratios


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--rounds", type=int, default=9)
    ap.add_argument("--target", choices=["2", "6", "all"], default="all")
    ap.add_argument("--no-compile", action="store_true", help="leave out the compiled cases")
    args = ap.parse_args()
    if args.threads < 1 or args.rounds < 1:
        sys.exit("targets_interleaved.py: --threads and --rounds must be at least 1")
    torch.set_num_threads(args.threads)
    tune_allocator_unless_disabled()  # as the benchmarks do
    calls, ratios = {}, []
    for compile_ in (False,) if args.no_compile else (False, True):
        c, r = cases(args.target, compile_)
        calls.update(c)
        ratios += r
    print(f"warming up {len(calls)} cases (compiled ones compile now)...", file=sys.stderr)
    for fn, _ in calls.values():
        fn()
    times = interleaved({k: fn for k, (fn, _) in calls.items()}, args.rounds)
    print(f"{args.threads} thread(s), {args.rounds} rounds, torch {torch.__version__}; median ms per view:")
    for k, (_, views) in calls.items():
        print(f"  {k:34s} {1000 * statistics.median(times[k]) / views:8.2f}")
    print("ratios (median over rounds of each round's ratio; lowest and highest round):")
    for target, num, den, line, kind in ratios:
        per = sorted(a / b for a, b in zip(times[num], times[den]))
        med = statistics.median(per)
        ok = med <= line if kind == "max" else med >= line
        want = f"{'<=' if kind == 'max' else '>='} {line:g}x"
        print(f"  target {target}: {num} / {den}: {med:5.2f}x  ({per[0]:.2f}-{per[-1]:.2f})  want {want}: "
              f"{'met' if ok else 'not met'}")


if __name__ == "__main__":
    main()
