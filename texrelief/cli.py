"""The ``texrelief`` command.

``texrelief render [SCENE.json] --out DIR`` renders every camera of a scene file
(or, with no file, the built-in default: the ``stones`` preset, displaced, with
its normal and AO maps, an orbit of 8 views at 256x256) and writes
``DIR/rgb_NNNN.png`` and ``DIR/buffers.npz`` as SCENE.md says. Bad input gets
one message naming the key or file and exit status 2; nothing half-written is
left in DIR.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

EXIT_BAD_INPUT = 2
#: modules that add a sub-command through ``add_cli(subparsers)``; the handler is set with
#: ``parser.set_defaults(func=handler)`` and returns the exit status
SUBCOMMAND_MODULES = ("texrelief.figures", "texrelief.generate", "texrelief.bench")

DEFAULT_SCENE = {
    "material": {"preset": "stones"},
    "grid": 100,
    "height_scale": 0.2,
    "displace": True,
    "normal": "map",
    "ao": True,
    "image": {"width": 256, "height": 256},
}


def default_scene_dict(views: int = 8, size: int = 256) -> dict:
    """The built-in default scene: stones, displacement + normal map + AO, an orbit of ``views``."""
    from .cameras import Cameras
    cams = Cameras.orbit(views, elevation=40.0, distance=3.2, azimuth0=20.0, width=size, height=size)
    d = json.loads(json.dumps(DEFAULT_SCENE))
    d["cameras"] = [{k: [round(x, 6) for x in v] if isinstance(v, list) else round(v, 6)
                     for k, v in cams.to_dict(i).items()} for i in range(views)]
    d["image"] = {"width": size, "height": size}
    return d


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="texrelief",
        description="Batched relief-mapping renderer in PyTorch: Phong, height-map displacement, "
                    "tangent-space normal mapping, ambient occlusion and parallax mapping "
                    "(offset, offset_limited, steep, occlusion, relief) for many cameras at once. "
                    "Conventions: SCENE.md.",
        epilog="Exit status: 0 on success, 2 on bad input (the message names the key or file), 1 on other errors.")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    r = sub.add_parser("render", help="render the cameras of a scene file (or the built-in default)",
                       description="Render every camera of SCENE (JSON, see SCENE.md) into DIR: rgb_0000.png, ... "
                                   "(8-bit RGB, one per camera, in file order) and buffers.npz (float32 rgb, mask, "
                                   "depth, normal, uv, position, channels-last). With no SCENE, render the built-in "
                                   "default (stones preset, displacement, normal map, AO, orbit of 8 views at "
                                   "256x256) and also write contact_sheet.png and scene.json.")
    r.add_argument("scene", nargs="?", help="scene file (JSON); omitted: the built-in default")
    r.add_argument("--out", required=True, metavar="DIR", help="output folder (created; files are replaced atomically)")
    r.add_argument("--batch", type=int, default=None, metavar="N",
                   help="views rendered at once (default: about 256K pixels per batch on a CPU, 4M on CUDA, "
                        "fewer under --max-memory)")
    r.add_argument("--device", default="cpu", help="torch device, e.g. cpu, cuda, cuda:1 (default cpu)")
    r.add_argument("--dtype", default="float32", choices=["float32", "float64"], help="compute precision")
    r.add_argument("--contact-sheet", action="store_true", help="also write contact_sheet.png for a scene file")
    r.add_argument("--threads", type=int, default=None, metavar="N", help="CPU threads for torch")
    r.add_argument("--max-memory", default=None, metavar="SIZE",
                   help="memory budget, e.g. 4G or 512M (default: half of the device's free memory); "
                        "the views are split into chunks to fit, or the command says what to lower")
    r.add_argument("--compile", action="store_true",
                   help="run the hot stages through torch.compile (faster after a first call of 10-60 s)")
    r.add_argument("--quiet", action="store_true",
                   help="no progress bars (drawn on stderr for a render or a writing that lasts over a second) "
                        "nor notes on stderr")
    r.set_defaults(func=_render)
    import importlib
    for mod in SUBCOMMAND_MODULES:  # each adds its own sub-command: add_cli(subparsers)
        try:
            m = importlib.import_module(mod)
        except ModuleNotFoundError as e:
            if e.name == mod:
                continue
            raise
        m.add_cli(sub)
    return p


def main(argv=None) -> int:
    parser = _parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return EXIT_BAD_INPUT
    from ._checks import TexreliefError
    from .allocator import tune_allocator_unless_disabled
    try:
        tune_allocator_unless_disabled()  # a process of ours: keep freed buffers (see texrelief.allocator)
        return int(args.func(args) or 0)
    except TexreliefError as e:
        print(f"texrelief {args.command}: error: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except OSError as e:  # the disk, a file the command writes or reads: no traceback, the file named
        where = f": {e.filename}" if e.filename else ""
        print(f"texrelief {args.command}: error: {e.strerror or e}{where}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"texrelief {args.command}: interrupted", file=sys.stderr)
        return 130


def _device(name: str):
    """``--device``: what :func:`texrelief._checks.usable_device` accepts (torch parses it and can
    allocate on it: CUDA present, the GPU index there)."""
    from ._checks import usable_device
    return usable_device(name, "--device")


def parse_size(text: str, where: str = "--max-memory") -> int:
    """``4G``, ``512M``, ``100K`` or a number of bytes."""
    from ._checks import TexreliefError
    t = str(text).strip().upper().removesuffix("B").removesuffix("I")
    mult = 1
    if t and t[-1] in "KMGT":
        mult = 1 << (10 * ("KMGT".index(t[-1]) + 1))
        t = t[:-1]
    try:
        v = float(t) * mult
    except ValueError:
        raise TexreliefError(f"{where}: expected a size such as 4G or 512M, got {text!r}") from None
    if not v > 0 or v != v or v == float("inf"):
        raise TexreliefError(f"{where}: expected a positive size, got {text!r}")
    return int(v)


#: public name of the ``--device`` parser, for the other sub-commands
device_from_name = _device


#: seconds a piece of work of ``texrelief render`` lasts before its progress bar is drawn
BAR_DELAY_S = 1.0


def _bar(args, **kwargs):
    """A progress bar on stderr (``texrelief._progress``), drawn once the work has lasted
    :data:`BAR_DELAY_S`; none with ``--quiet``. Cleared when closed."""
    from ._progress import progress_bar
    return progress_bar(auto=False, disable=args.quiet, delay=BAR_DELAY_S, leave=False, dynamic_ncols=True, **kwargs)


def _render(args) -> int:
    import torch

    from ._checks import TexreliefError
    from .output import atomic_dir, check_out_dir, contact_sheet, write_png, write_result
    from .render import NPZ_OUTPUTS, render
    from .scene import load_scene, scene_from_dict

    check_out_dir(args.out)  # before any work
    if args.batch is not None and args.batch < 1:
        raise TexreliefError(f"--batch: expected a positive number of views, got {args.batch}")
    if args.threads is not None:
        if args.threads < 1:
            raise TexreliefError(f"--threads: expected a positive number, got {args.threads}")
        torch.set_num_threads(args.threads)
    device = _device(args.device)
    dtype = getattr(torch, args.dtype)
    if args.scene:
        scene, cams = load_scene(args.scene, device=device, dtype=dtype)
        d = None
    else:
        d = default_scene_dict()
        scene, cams = scene_from_dict(d, device=device, dtype=dtype)
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    from .render import available_memory
    budget = parse_size(args.max_memory) if args.max_memory else available_memory(device) // 2
    compile_s = None
    if args.compile:
        from ._compile import dynamic_threads
        dynamic_threads()  # (its switch refused here, before the note and any work, when it is not on/off)
        if not args.quiet:
            print("texrelief render: compiling the hot stages first (10-60 s the first time on a machine; "
                  "Inductor keeps them on disk for later runs)", file=sys.stderr, flush=True)
        # compile on two views, then on up to 16 (torch.compile specialises sizes of 1 and
        t0 = time.perf_counter()  # sizes that happen to be equal; more views reach more code paths, each
        for k in sorted({2, min(len(cams), 16)}):  # compiled on first use), so the line below times the rendering
            render(scene, cams[:k], batch_size=args.batch, max_memory=budget, compile=True, outputs=NPZ_OUTPUTS)
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        compile_s = time.perf_counter() - t0
    n = len(cams)
    # bars only for work that lasts (tqdm's delay): a default render is over in ~0.1 s
    bar = _bar(args, total=n, desc="render", unit="view")
    t0 = time.perf_counter()
    try:
        res = render(scene, cams, batch_size=args.batch, max_memory=budget, compile=args.compile,
                     outputs=NPZ_OUTPUTS, progress=lambda done, total: bar.update(done - bar.n))
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        dt = time.perf_counter() - t0
    finally:
        bar.close()
    with atomic_dir(args.out) as tmp:
        bar = _bar(args, total=n + 1, desc="write", unit="file")
        try:
            write_result(tmp, res, progress=lambda done, total: bar.update(done - bar.n))
        finally:
            bar.close()
        if d is not None or args.contact_sheet:
            rgb = res.rgb.permute(0, 2, 3, 1).cpu().double().numpy()
            write_png(os.path.join(tmp, "contact_sheet.png"), contact_sheet(list(rgb)))
        if d is not None:
            with open(os.path.join(tmp, "scene.json"), "w") as f:
                json.dump(d, f, indent=2)
    print(f"rendered {n} views in {dt:.3f} s ({1000 * dt / n:.1f} ms/view)"
          + (f" after {compile_s:.1f} s of compilation" if compile_s is not None else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
