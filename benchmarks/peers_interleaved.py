"""texrelief against OpenGL on Mesa llvmpipe, timed in turn in one process (not a benchmark; a ratio aid).

    python benchmarks/peers_interleaved.py                 # eager and compiled, 9 rounds
    python benchmarks/peers_interleaved.py --rounds 15 --no-compile

Target 1 of issue 3 asks texrelief to be at least 2x faster per view than OpenGL on llvmpipe
(the default scene, 16 views at 256x256, one thread each). ``test_peers.py`` times each renderer
in its own benchmark, minutes apart, and on a shared machine two runs minutes apart differ by
10-50%: here every case renders once per round, round after round, so all of them meet the same
noise and their ratios hold where the absolute times do not. Cases: texrelief eager and compiled,
every buffer and the image alone (``outputs=()``); OpenGL (``gl_reference.GLRenderer``, the
independent GLSL implementation of SCENE.md the tests compare against) with every buffer read
back, and drawing only. Prints each case's median ms per view (wall) and its speed-up over each
OpenGL case. Needs moderngl and an EGL driver (see the README's Tests section).
"""
import argparse
import os
import statistics
import sys

os.environ.setdefault("LP_NUM_THREADS", "1")  # llvmpipe reads it when its first screen is made

import torch  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import texrelief as tr  # noqa: E402
from interleave import interleaved  # noqa: E402
from texrelief.bench import standard_views  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rounds", type=int, default=9)
    ap.add_argument("--no-compile", action="store_true", help="leave out the compiled cases")
    args = ap.parse_args()
    try:
        import gl_reference as G
        gl = G.GLRenderer(256, 256)
    except Exception as e:  # no moderngl, no EGL
        sys.exit(f"peers_interleaved.py: no headless OpenGL 3.3 context ({type(e).__name__}: {e}); "
                 "pip install moderngl, and an EGL driver")
    torch.set_num_threads(int(os.environ["LP_NUM_THREADS"]))
    tr.tune_allocator()  # as the benchmarks do
    views = 16
    scene = tr.Scene(material=tr.Material.preset("stones"))
    cams = standard_views(views)
    maps, settings, gl_views = G.from_texrelief(scene, cams)
    gl.set_scene(maps, settings)

    cases = {"OpenGL, every buffer read back": lambda: gl.draw_views(gl_views, read=True),
             "OpenGL, draw only": lambda: gl.draw_views(gl_views)}
    for compiled in (False,) if args.no_compile else (False, True):
        kind = "compiled" if compiled else "eager"
        cases[f"texrelief {kind}, every buffer"] = lambda c=compiled: tr.render(scene, cams, compile=c)
        cases[f"texrelief {kind}, the image alone"] = lambda c=compiled: tr.render(scene, cams, compile=c,
                                                                                   outputs=())
    for fn in cases.values():  # warm-up (and compilation)
        fn()
        fn()
    times = interleaved(cases, args.rounds)
    ms = {k: 1000 * statistics.median(v) / views for k, v in times.items()}
    gl_all, gl_draw = ms["OpenGL, every buffer read back"], ms["OpenGL, draw only"]
    print(f"default scene, {views} views at 256x256, one thread each ({gl.ctx.info['GL_RENDERER']}), "
          f"median of {args.rounds} interleaved rounds, ms per view:")
    for k, v in ms.items():
        line = f"  {k:34s} {v:8.2f}"
        if k.startswith("texrelief"):
            line += f"   {gl_all / v:5.2f}x faster than OpenGL with every buffer, {gl_draw / v:5.2f}x than drawing only"
        print(line)
    gl.release()


if __name__ == "__main__":
    main()
