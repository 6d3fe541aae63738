"""Render speed of several commits, measured in one process, interleaved (not a benchmark; an A/B aid).

    python benchmarks/compare_commits.py c43b411 HEAD                 # default scene, 16 views, 1 thread, eager
    python benchmarks/compare_commits.py c43b411 . --compile --threads 2
    python benchmarks/compare_commits.py HEAD~1 . --image-only --rounds 15
    python benchmarks/compare_commits.py HEAD~1 . --parallax occlusion --compile     # flat bricks, 32 layers
    python benchmarks/compare_commits.py 9d4bd30 . --samples 8      # render_samples of the built-in spec
    python benchmarks/compare_commits.py c9c8897 . --samples 8 --parallax occlusion   # its parallax mode

On a shared machine two runs of the benchmark suite minutes apart can differ by 10-30%; timing
each commit's render in turn, round after round, in the same process exposes them all to the
same noise, so their ratio holds where the absolute times do not. Each commit's ``texrelief``
package is extracted (``git archive``) under a temporary folder as ``texrelief_<n>`` (its imports
are relative); ``.`` is the working tree. Prints each commit's median ms per view and its ratio to
the first one.
"""
import argparse
import importlib
import os
import shutil
import statistics
import subprocess
import sys
import tempfile

from interleave import interleaved

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def load(rev: str, k: int, tmp: str):
    """The ``texrelief`` package of ``rev`` (``.``: the working tree), imported as ``texrelief_<k>``."""
    name = f"texrelief_{k}"
    dest = os.path.join(tmp, name)
    if rev == ".":
        shutil.copytree(os.path.join(REPO, "texrelief"), dest, ignore=shutil.ignore_patterns("__pycache__"))
    else:
        archive = subprocess.run(["git", "archive", rev, "texrelief"], cwd=REPO, capture_output=True, check=True).stdout
        subprocess.run(["tar", "-x", "-C", tmp], input=archive, check=True)
        os.rename(os.path.join(tmp, "texrelief"), dest)
    return importlib.import_module(name)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("revs", nargs="+", help="git revisions, '.' for the working tree")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--compile", action="store_true")
    ap.add_argument("--views", type=int, default=16)
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--grid", type=int, default=100)
    ap.add_argument("--rounds", type=int, default=11)
    ap.add_argument("--image-only", action="store_true", help="render(..., outputs=()) where a commit has it")
    ap.add_argument("--parallax", default=None, help="a parallax mode, 32 layers, on the flat bricks preset "
                    "(the parallax benchmarks' scene) instead of the default scene; with --samples, the "
                    "built-in spec with this parallax mode (its layers)")
    ap.add_argument("--samples", type=int, default=None, metavar="N",
                    help="instead of a render: render_samples of the built-in spec's samples 0..N-1 (the dataset "
                         "path; ms per sample)")
    args = ap.parse_args()
    import torch
    torch.set_num_threads(args.threads)
    tmp = tempfile.mkdtemp(prefix="texrelief-ab-")
    sys.path.insert(0, tmp)
    try:
        calls = {}
        for k, rev in enumerate(args.revs):
            tr = load(rev, k, tmp)
            if k == 0 and hasattr(tr, "tune_allocator"):
                # as the benchmarks and the command do: else malloc's thresholds, which it adjusts as
                # the process runs, decide whether a render's large blocks pay fresh page faults,
                # differently for each commit (see the README, "Freed buffers kept")
                tr.tune_allocator()
            if args.samples:
                data = importlib.import_module(f"{tr.__name__}.data")
                spec = data.default_spec() if not args.parallax else \
                    data.spec_from_dict({"parallax": {"mode": args.parallax}})
                data.render_samples(spec, range(args.samples), compile=args.compile)  # warm-up (the materials)
                calls[rev] = (lambda data=data, spec=spec: data.render_samples(spec, range(args.samples),
                                                                                compile=args.compile))
                continue
            if args.parallax:
                scene = tr.Scene(material=tr.Material.preset("bricks"), grid=args.grid, displace=False,
                                 parallax=tr.Parallax(mode=args.parallax, layers=32))
            else:
                scene = tr.Scene(material=tr.Material.preset("stones"), grid=args.grid)
            cams = tr.Cameras.orbit(args.views, elevation=40.0, distance=3.2, azimuth0=20.0, width=args.size,
                                    height=args.size)
            kw = {"compile": args.compile}
            if args.image_only:
                kw["outputs"] = ()
            try:
                tr.render(scene, cams, **kw)  # warm-up (and compilation)
            except TypeError:  # a commit without outputs=
                del kw["outputs"]
                tr.render(scene, cams, **kw)
            tr.render(scene, cams, **kw)
            calls[f"{rev}{'' if kw.get('outputs') is None else ' (image only)'}"] = \
                (lambda tr=tr, scene=scene, cams=cams, kw=kw: tr.render(scene, cams, **kw))
        times = interleaved(calls, args.rounds)
        mode = f"{args.threads} thread(s), {'compiled' if args.compile else 'eager'}, median of {args.rounds}"
        if args.samples:
            how = f" with {args.parallax} parallax" if args.parallax else ""
            print(f"render_samples of the built-in spec's samples 0..{args.samples - 1}{how}, {mode}")
        else:
            what = f"flat bricks ({args.parallax} parallax" if args.parallax else "default scene (stones"
            print(f"{what}, grid {args.grid}), {args.views} views at {args.size}x{args.size}, {mode}")
        per, unit = (args.samples, "sample") if args.samples else (args.views, "view")
        first = None
        for k, v in times.items():
            ms = statistics.median(v) * 1000 / per
            first = first or ms
            print(f"  {k:28s} {ms:8.2f} ms/{unit}   x{ms / first:.3f}")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
