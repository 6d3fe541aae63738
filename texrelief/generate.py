"""``texrelief generate``: a randomised, labelled dataset as WebDataset tar shards, resumable.

``texrelief generate [SPEC.json] --out DIR --count N [--shard-size S]`` renders
samples ``0 .. N-1`` of a :class:`~texrelief.spec.Spec` (the built-in
:data:`~texrelief.spec.DEFAULT_SPEC` without a file) into

- ``DIR/shard-000000.tar``, ... : shard s holds samples ``[s S, (s + 1) S)``,
  each as ``KEY.png`` (8-bit rgb), ``KEY.npz`` (float buffers, K, extrinsics)
  and ``KEY.json`` (every parameter), written by ``webdataset.TarWriter``;
- ``DIR/shard-000000.json``, ... : a sidecar per complete shard (its sample
  range, byte count, SHA-256, the run id, and how it was rendered: ``rendered``,
  see :func:`render_path`);
- ``DIR/manifest.json``: the spec, seed, and the shard list with counts,
  checksums and ``rendered``, written once every shard is complete.

Scaling out: process I of K (``--shard-index I --num-shards K``, or ``RANK`` /
``WORLD_SIZE`` from torchrun) does the shards s with ``s % K == I``; the layout
does not depend on K, so any number of processes, in any mix of runs, makes
the same files. Whichever process finds every shard complete at its end writes
the manifest (the same bytes whoever writes it).

Nothing is lost: a shard is written to a hidden temporary name, flushed to
disk, its sidecar written, and then renamed into place, so a ``shard-*.tar``
that exists is complete. Re-running the same command after a crash, Ctrl-C or
kill keeps the complete shards (re-checking their SHA-256), renders the others,
and ends with exactly N samples. A larger ``--count`` later keeps the full
shards and renders the rest; a folder made with another spec, seed, shard size
or compression is refused. Everything is deterministic: the same arguments give
the same bytes on the same software stack.

A write that fails (a full disk: ``ENOSPC``) stops the run with one message naming the file and exit
status 1; the shards completed before are kept, the one being written is removed (no temporary file,
no partial ``shard-*.tar``), and re-running the same command resumes. ``tests/test_faults.py`` checks
this, a killed process, and a resume after a crash at each write step (:data:`FAULT_POINTS`).
"""
from __future__ import annotations

import glob
import hashlib
import json
import os
import signal
import socket
import sys
import time
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, replace

from ._checks import TexreliefError, check_int
from ._npz import deflater
from .data import NPZ_ARRAYS, encode_sample, load_material, render_samples
from .output import make_out_folder
from .spec import Spec, default_spec, load_spec, spec_to_dict

FORMAT = "texrelief-webdataset/1"
MANIFEST = "manifest.json"
#: samples rendered per render_samples call inside a shard
RENDER_CHUNK = 8
#: threads encoding the samples (PNG and deflate, which free the GIL) while the next chunk renders (torch
#: takes every core but one). With zlib's deflate a sample's npz cost ~2.5x its rendering on one core
#: and two encoders were best; ISA-L's (texrelief._npz) brought a sample's encoding to ~15 ms of a
#: core, under its ~22 ms rendering, and one is: 2-core AMD machine, 96 samples of the built-in spec,
#: 33.2-38.0 samples/s with 1, 33.4-36.6 with 2, 32.4-35.0 with 3 (--uncompressed 33.8-34.4 with 1,
#: 28.8-30.2 with 2)
ENCODE_THREADS = 1
#: a temporary file untouched for this long belongs to a dead run (any host) and is removed
STALE_TMP_S = 600
#: test hook: ``TEXRELIEF_FAULT_AT=POINT:N`` ends the process (``os._exit(FAULT_EXIT)``, no clean-up, as a
#: kill or a power cut would) the N-th time it reaches POINT; unset, :func:`_fault` does nothing
FAULT_ENV = "TEXRELIEF_FAULT_AT"
FAULT_EXIT = 86
#: the write steps, in order: a sample written to the temporary tar; the temporary tar complete and
#: fsynced; the sidecar's temporary file written; the sidecar in place; the tar renamed into place; the
#: manifest's temporary file written
FAULT_POINTS = ("sample", "tar-synced", "sidecar-tmp", "sidecar-placed", "tar-placed", "manifest-tmp")
_FAULT_COUNTS: dict = {}


def shard_name(s: int) -> str:
    return f"shard-{s:06d}.tar"


def sidecar_name(s: int) -> str:
    return f"shard-{s:06d}.json"


def run_id(spec: Spec, shard_size: int, compress: bool) -> str:
    """What a dataset is: the spec, its seed, the shard size, the npz compression. A folder of another
    run id is refused. How a shard was rendered (:func:`render_path`) is not in it: resuming on
    another device, compiled or not, or with another batch size is allowed and said."""
    d = {"format": FORMAT, "spec": spec_to_dict(spec), "shard_size": shard_size, "compress": compress}
    return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()


def render_path(device, compile: bool, batch_size: int | None) -> dict:
    """How a shard is rendered, recorded in its sidecar and the manifest (``rendered``): the device
    type, ``compile``, the views per render call (``None``: render's own chunks), torch's and
    texrelief's versions. Shards that differ in it hold the same samples to float rounding (eager
    against compiled ~1e-4, an 8-bit pixel now and then one level apart; batch sizes in the last
    bits), not the same bytes."""
    import torch

    from . import __version__
    return {"device": torch.device(device).type, "compile": bool(compile), "batch_size": batch_size,
            "torch": torch.__version__, "texrelief": __version__}


def _mixed_paths(sides: list, path: dict) -> str | None:
    """A line saying how the complete shards whose sidecars are ``sides`` were rendered where that is
    not ``path`` (None when they all were, or when their sidecars, from an earlier texrelief, do not say)."""
    other: dict = {}
    for side in sides:
        was = side.get("rendered")
        if isinstance(was, dict) and was != path:
            for k in set(was) | set(path):
                if was.get(k) != path.get(k):
                    other.setdefault(k, set()).add(_said(was.get(k)))
    if not other:
        return None
    was = ", ".join(f"{k} {' / '.join(sorted(v))}" for k, v in sorted(other.items()))
    now = ", ".join(f"{k} {_said(path.get(k))}" for k in sorted(other))
    return (f"complete shards here were rendered with {was}; this run renders with {now}: the samples agree "
            "to float rounding, not byte for byte (each shard's sidecar and the manifest say how it was rendered)")


def _said(v) -> str:
    return "default" if v is None else str(v)


@dataclass(frozen=True)
class Layout:
    """``count`` samples in shards of ``shard_size``; process ``rank`` of ``world`` owns shards s % world == rank."""

    count: int
    shard_size: int
    rank: int = 0
    world: int = 1

    @property
    def num_shards(self) -> int:
        return -(-self.count // self.shard_size)

    def samples(self, s: int) -> range:
        return range(s * self.shard_size, min((s + 1) * self.shard_size, self.count))

    def mine(self) -> list:
        return list(range(self.rank, self.num_shards, self.world))


def generate(spec: Spec | None, out, count: int, shard_size: int = 100, shard_index: int = 0, num_shards: int = 1,
             device="cpu", batch_size: int | None = None, compress: bool = True, progress: bool = True,
             log=None, compile: bool = False) -> dict:
    """Render this process's shards of a dataset into ``out`` (see the module docstring).

    Args:
        spec: the :class:`~texrelief.spec.Spec` (None: the built-in default).
        out: the dataset folder (created).
        count: N, samples in the whole dataset.
        shard_size: samples per shard.
        shard_index, num_shards: this process is I of K.
        device: render device.
        batch_size: views per render call (see :func:`~texrelief.data.render_samples`).
        compress: deflate the ``.npz`` members (~1.8x smaller; by ISA-L, the ``isal`` package of
            the ``data`` extra: ~4 ms a 256x256 sample, against ~45 ms for zlib's fastest level).
        progress: show a tqdm bar (samples/s, time left) on stderr.
        log: callable for one-line messages (default: print to stderr).
        compile: render through ``torch.compile`` (``render(..., compile=True)``): the first shard
            pays the compilation (tens of seconds; Inductor's disk cache shortens later runs), then
            samples render ~1.5x faster on a CPU. The samples agree with eager ones to ~1e-4, not
            bit for bit (an 8-bit pixel now and then one level apart).

    Returns:
        ``{"rendered": samples rendered now, "kept": shards kept, "shards": this process's shards,
        "seconds": render-and-write time, "manifest": its path or None while shards are missing}``.
    """
    spec = spec or default_spec()
    log = log or (lambda msg: print(msg, file=sys.stderr))
    lay = Layout(check_int(count, "--count", lo=1), check_int(shard_size, "--shard-size", lo=1),
                 check_int(shard_index, "--shard-index", lo=0), check_int(num_shards, "--num-shards", lo=1))
    if lay.rank >= lay.world:
        raise TexreliefError(f"--shard-index: expected a value in [0, {lay.world - 1}] for --num-shards "
                             f"{lay.world}, got {lay.rank}")
    for m in spec.materials:  # load (and check) every material once, before anything is written
        load_material(m, device)
    _check_packages(compress)
    out = os.path.abspath(os.fspath(out))
    make_out_folder(out, out)  # (nothing written yet: a bad --out is exit 2, not a failure to resume from)
    run = run_id(spec, lay.shard_size, compress)
    _check_folder(out, lay, run)
    man = _read_sidecar(os.path.join(out, MANIFEST))
    if man is not None and man.get("count") != lay.count:  # the dataset grows: its manifest is out of date
        os.remove(os.path.join(out, MANIFEST))
    mine = lay.mine()
    _remove_stale_tmp(out, mine)
    todo, done = [], []  # (done: the complete shards' sidecars)
    for s in mine:
        why, side = _shard_state(out, lay, s, run)
        if why is None:
            done.append(side)
        else:
            if why != "missing":
                log(f"texrelief generate: {shard_name(s)}: {why}; rendering it again")
            todo.append(s)
    kept = len(done)
    path = render_path(device, compile, batch_size)
    mixed = _mixed_paths(done, path) if todo else None
    n_todo = sum(len(lay.samples(s)) for s in todo)
    who = f"process {lay.rank} of {lay.world}: " if lay.world > 1 else ""
    log(f"texrelief generate: {who}{len(mine)} of {lay.num_shards} shards, {kept} complete, "
        f"{len(todo)} to render ({n_todo} samples) into {out}")
    if mixed:
        log(f"texrelief generate: note: {mixed}")
    from ._progress import progress_bar
    bar = progress_bar(auto=False, total=n_todo, unit="sample", disable=not progress, dynamic_ncols=True, smoothing=0.1,
               desc=f"rank {lay.rank}" if lay.world > 1 else "generate")
    t0 = time.perf_counter()
    try:
        for s in todo:
            _write_shard(out, lay, s, run, spec, device, batch_size, compress, bar.update, compile, path)
    finally:
        bar.close()
    dt = time.perf_counter() - t0
    manifest = _write_manifest_if_complete(out, lay, run, spec, compress)
    if n_todo:
        log(f"texrelief generate: rendered {n_todo} samples in {dt:.1f} s ({n_todo / max(dt, 1e-9):.2f} samples/s)")
    if manifest:
        log(f"texrelief generate: all {lay.num_shards} shards ({lay.count} samples) complete: {manifest}")
    else:
        log(f"texrelief generate: this process's shards are complete; {MANIFEST} is written by whichever "
            "process completes the last shard")
    return {"rendered": n_todo, "kept": kept, "shards": mine, "seconds": dt, "manifest": manifest}


def _check_packages(compress: bool) -> None:
    """The packages of the ``data`` extra that writing shards takes, before anything is written."""
    try:
        import webdataset  # noqa: F401
    except ImportError:
        raise TexreliefError("generate writes WebDataset shards: it needs the webdataset package "
                             "(pip install 'texrelief[data]')") from None
    if compress:
        deflater()


# ----------------------------------------------------------------------------- shard states

def _read_sidecar(path) -> dict | None:
    try:
        with open(path, "rb") as f:
            d = json.loads(f.read().decode("utf-8"))
        return d if isinstance(d, dict) else None
    except (OSError, ValueError):
        return None


def _check_folder(out, lay: Layout, run: str) -> None:
    """Refuse a folder that holds another dataset (another spec, seed, shard size) or more shards."""
    for p in sorted(glob.glob(os.path.join(glob.escape(out), "shard-*.json"))) + [os.path.join(out, MANIFEST)]:
        d = _read_sidecar(p)
        if d is not None and d.get("run") != run:
            raise TexreliefError(f"--out {out}: holds a dataset made with another spec, seed, --shard-size or "
                                 f"npz compression ({os.path.basename(p)}); use another --out, or remove the folder")
    for p in glob.glob(os.path.join(glob.escape(out), "shard-*.tar")):
        stem = os.path.basename(p)[len("shard-"):-len(".tar")]
        if stem.isdigit() and int(stem) >= lay.num_shards:
            raise TexreliefError(f"--out {out}: holds {os.path.basename(p)}, beyond the {lay.num_shards} shards of "
                                 f"--count {lay.count} (made with a larger --count?); use another --out")


def _shard_state(out, lay: Layout, s: int, run: str, verify: bool = True) -> tuple:
    """``(None, sidecar)`` when shard ``s`` is complete (its SHA-256 re-checked when ``verify``;
    ``sidecar``: the dict it was checked against), else ``(why not, None)``."""
    tar = os.path.join(out, shard_name(s))
    if not os.path.exists(tar):
        return "missing", None
    side = _read_sidecar(os.path.join(out, sidecar_name(s)))
    r = lay.samples(s)
    if side is None or side.get("run") != run or side.get("first") != r.start or side.get("count") != len(r):
        return "no valid sidecar", None
    if os.path.getsize(tar) != side.get("bytes"):
        return f"size {os.path.getsize(tar)} bytes, expected {side.get('bytes')}", None
    if verify and _sha256(tar) != side.get("sha256"):
        return "checksum mismatch", None
    return None, side


def _sha256(path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _tmp_name(out, final) -> str:
    return os.path.join(out, f".{os.path.basename(final)}.{socket.gethostname()}.{os.getpid()}.tmp")


def _remove_stale_tmp(out, shards) -> None:
    """Remove temporary files of ``shards`` (and of the manifest) left by a killed run: of this host and
    a dead pid, or stale."""
    host = socket.gethostname()
    for final in [MANIFEST] + [name(s) for s in shards for name in (shard_name, sidecar_name)]:
        for p in glob.glob(os.path.join(glob.escape(out), f".{final}.*.tmp")):
            parts = os.path.basename(p)[len(final) + 2:-len(".tmp")].rsplit(".", 1)
            dead = len(parts) == 2 and parts[0] == host and parts[1].isdigit() and not _alive(int(parts[1]))
            try:
                if dead or time.time() - os.path.getmtime(p) > STALE_TMP_S:
                    os.remove(p)
            except FileNotFoundError:
                pass


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass
    return True


# ----------------------------------------------------------------------------- writing

class _HashingFile:
    """A write-only stream that hashes and counts what passes through to ``f``."""

    def __init__(self, f):
        self.f, self.h, self.n = f, hashlib.sha256(), 0

    def write(self, b):
        self.h.update(b)
        self.n += len(b)
        return self.f.write(b)

    def flush(self):
        self.f.flush()


def _fault(point: str) -> None:
    """The test hook of :data:`FAULT_ENV` (a no-op unless it is set)."""
    want = os.environ.get(FAULT_ENV)
    if not want:
        return
    name, _, n = want.partition(":")
    if name not in FAULT_POINTS or not (n or "1").isdigit():
        raise RuntimeError(f"${FAULT_ENV}: expected POINT:N with POINT one of {', '.join(FAULT_POINTS)}, got {want!r}")
    if name == point:
        _FAULT_COUNTS[point] = _FAULT_COUNTS.get(point, 0) + 1
        if _FAULT_COUNTS[point] == int(n or 1):
            os._exit(FAULT_EXIT)


def _named(e: OSError, path) -> OSError:
    """``e`` naming ``path`` where it names no file, or a temporary one (a failed write names none)."""
    f = e.filename
    if not isinstance(f, (str, bytes, os.PathLike)) or os.path.basename(os.fsdecode(f)).startswith("."):
        e.filename, e.filename2 = os.fspath(path), None
    return e


def _write_atomic(path, data: bytes, what: str) -> None:
    """Write ``data`` to ``path`` through a temporary file, flushed to disk, then renamed (``what``:
    ``sidecar`` or ``manifest``, for the :func:`_fault` hook)."""
    tmp = _tmp_name(os.path.dirname(path), path)
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        _fault(f"{what}-tmp")
        os.replace(tmp, path)
    except OSError as e:
        raise _named(e, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def _fsync_dir(path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _write_shard(out, lay: Layout, s: int, run: str, spec, device, batch_size, compress, advance,
                 compile: bool, path: dict) -> None:
    """Render shard ``s`` into a temporary file; sidecar, then rename: the tar appears only when complete.
    ``path`` is :func:`render_path` of ``device, compile, batch_size``, for the sidecar."""
    import webdataset as wds
    final, side_path = os.path.join(out, shard_name(s)), os.path.join(out, sidecar_name(s))
    tmp = _tmp_name(out, final)
    r = lay.samples(s)
    placed = False
    try:
        with open(tmp, "wb") as raw:
            hf = _HashingFile(raw)
            # fixed mtime, user and mode: the same samples give the same tar bytes
            with wds.TarWriter(hf, encoder=False, mtime=0, user="texrelief", group="texrelief") as tw:
                # PNG and deflate (which free the GIL) of one chunk overlap the rendering of the next; the
                # samples are written in order whichever thread encoded them
                pool, pending = ThreadPoolExecutor(ENCODE_THREADS), deque()
                try:
                    for c0 in range(r.start, r.stop, RENDER_CHUNK):
                        for smp in render_samples(spec, range(c0, min(c0 + RENDER_CHUNK, r.stop)), device,
                                                  batch_size, compile):
                            pending.append(pool.submit(encode_sample, smp, compress))
                        while len(pending) > (RENDER_CHUNK if c0 + RENDER_CHUNK < r.stop else 0):
                            tw.write(pending.popleft().result())
                            _fault("sample")
                            advance(1)
                            if _STOP["signal"] is not None:
                                raise KeyboardInterrupt
                finally:
                    pool.shutdown(wait=True, cancel_futures=True)
            raw.flush()
            os.fsync(raw.fileno())
        _fault("tar-synced")
        side = {"format": FORMAT, "run": run, "shard": s, "file": shard_name(s), "first": r.start,
                "count": len(r), "bytes": hf.n, "sha256": hf.h.hexdigest(),
                "rendered": path}
        _write_atomic(side_path, _json_bytes(side), "sidecar")
        placed = True
        _fault("sidecar-placed")
        os.replace(tmp, final)
        placed = False
        _fault("tar-placed")
        _fsync_dir(out)
    except OSError as e:
        if placed:  # the tar did not follow its sidecar: leave neither (after a crash here, resume redoes it)
            try:
                os.remove(side_path)
            except OSError:
                pass
        raise _named(e, final)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def _json_bytes(d) -> bytes:
    return (json.dumps(d, indent=1, sort_keys=True) + "\n").encode()


def _write_manifest_if_complete(out, lay: Layout, run, spec, compress) -> str | None:
    shards = []
    for s in range(lay.num_shards):
        why, side = _shard_state(out, lay, s, run, verify=False)
        if why is not None:
            return None
        shards.append({k: side[k] for k in ("file", "first", "count", "bytes", "sha256")})
        if "rendered" in side:  # (a sidecar of an earlier texrelief does not say)
            shards[-1]["rendered"] = side["rendered"]
    from . import __version__
    man = {"format": FORMAT, "texrelief": __version__, "run": run, "seed": spec.seed, "count": lay.count,
           "shard_size": lay.shard_size, "num_shards": lay.num_shards, "npz_compressed": compress,
           "members": {"png": "rgb, 8-bit", "npz": "float32 channels-last (mask bool) " + ", ".join(NPZ_ARRAYS),
                       "json": "parameters (texrelief.data.render_samples 'params')"},
           "spec": spec_to_dict(spec), "shards": shards}
    path = os.path.join(out, MANIFEST)
    _write_atomic(path, _json_bytes(man), "manifest")
    _fsync_dir(out)
    return path


# ----------------------------------------------------------------------------- command line

def add_cli(sub) -> None:
    p = sub.add_parser(
        "generate", help="render a randomised, labelled dataset into WebDataset tar shards (resumable)",
        description="Render samples 0..N-1 drawn from SPEC (JSON; omitted: the built-in default, both presets, "
                    "orbit views, random lights) into DIR/shard-000000.tar, ... (per sample KEY.png rgb, KEY.npz "
                    "float buffers + K + extrinsics, KEY.json parameters) and DIR/manifest.json. Re-running the "
                    "same command resumes: complete shards are kept (checksums verified), the others redone. "
                    "Process I of K (--shard-index/--num-shards, or RANK/WORLD_SIZE under torchrun) does the "
                    "shards s with s % K == I.")
    p.add_argument("spec", nargs="?", help="randomisation spec (JSON); omitted: the built-in default")
    p.add_argument("--out", required=True, metavar="DIR", help="dataset folder (created; resumed if it exists)")
    p.add_argument("--count", required=True, type=int, metavar="N", help="samples in the whole dataset")
    p.add_argument("--shard-size", type=int, default=100, metavar="S", help="samples per tar shard (default 100)")
    p.add_argument("--seed", type=int, default=None, help="replaces the spec's seed")
    p.add_argument("--shard-index", type=int, default=None, metavar="I",
                   help="this process's index (default: $RANK, else 0)")
    p.add_argument("--num-shards", type=int, default=None, metavar="K",
                   help="number of processes sharing the work (default: $WORLD_SIZE, else 1)")
    p.add_argument("--device", default="cpu",
                   help="torch device (default cpu; 'cuda' under torchrun means cuda:$LOCAL_RANK)")
    p.add_argument("--batch", type=int, default=None, metavar="N",
                   help="views rendered at once when samples share a material, modes and size (default: "
                        "all of them, in render's memory-bounded chunks)")
    p.add_argument("--uncompressed", action="store_true", help="store the .npz members without deflate (~1.8x "
                                                               "larger; deflate by ISA-L costs ~4 ms a 256x256 "
                                                               "sample)")
    p.add_argument("--threads", type=int, default=None, metavar="N",
                   help="CPU threads for torch (default: all cores but one, left to the thread that encodes "
                        "the PNG and npz members; on many cores, several processes with --num-shards beat one with "
                        "many threads)")
    p.add_argument("--compile", action="store_true",
                   help="render through torch.compile: the first shard pays tens of seconds of compilation, then "
                        "samples render ~1.5x faster on a CPU (equal to eager ones to ~1e-4, not bit for bit)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_generate)


def _env_int(name):
    v = os.environ.get(name)
    if v is None or v == "":
        return None
    try:
        return int(v)
    except ValueError:
        raise TexreliefError(f"${name}: expected an integer, got {v!r}") from None


def _generate(args) -> int:
    import torch

    from .cli import device_from_name
    if args.threads is not None and args.threads < 1:
        raise TexreliefError(f"--threads: expected a positive number, got {args.threads}")
    if args.batch is not None and args.batch < 1:
        raise TexreliefError(f"--batch: expected a positive number of views, got {args.batch}")
    rank = args.shard_index if args.shard_index is not None else _env_int("RANK") or 0
    world = args.num_shards if args.num_shards is not None else _env_int("WORLD_SIZE") or 1
    device = args.device
    if device == "cuda" and _env_int("LOCAL_RANK") is not None:
        device = f"cuda:{_env_int('LOCAL_RANK')}"
    device = device_from_name(device)
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    elif device.type == "cpu":  # leave a core to the PNG / deflate thread: oversubscribed, torch's threads stall
        torch.set_num_threads(max(1, torch.get_num_threads() - 1))
    spec = load_spec(args.spec) if args.spec else default_spec()
    if args.seed is not None:
        spec = replace(spec, seed=check_int(args.seed, "--seed", lo=0, hi=(1 << 63) - 1))
    # Ctrl-C, and SIGTERM (how Slurm and torchrun stop a job), clean up and exit 130
    old = {sig: signal.signal(sig, _interrupt) for sig in (signal.SIGINT, signal.SIGTERM)}
    _STOP["signal"] = None
    try:
        generate(spec, args.out, args.count, args.shard_size, rank, world, device, args.batch,
                 compress=not args.uncompressed, progress=not args.quiet, compile=args.compile)
    except OSError as e:
        where = f" ({e.filename})" if e.filename else ""
        print(f"texrelief generate: error: {e.strerror or e}{where}; the complete shards in {args.out} are kept, "
              "re-run the same command to resume", file=sys.stderr)
        return 1
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)
    return 0


_STOP = {"signal": None}


def _interrupt(signum, frame):
    """Raise KeyboardInterrupt now, and remember the request: an exception raised while Python runs a
    finaliser (``__del__``) is dropped, so the shard loop checks the flag after every sample too."""
    _STOP["signal"] = signum
    raise KeyboardInterrupt
