"""Whether a render is bound by kernel launches on a GPU (a profiling aid, not a benchmark): the
default scene, N views in one call, profiled once after a warm-up (``torch.profiler``), then timed.

    python benchmarks/launches.py --device cuda --views 256     # (a step of benchmarks/gpu_check.sh)
    python benchmarks/launches.py --views 16 --rounds 2         # CPU: the ATen operations only

Prints the call's wall time (median of the rounds, synchronised), its ATen operations, and on CUDA
the kernels it launched and the GPU's time in them: where that time is a small part of the wall
time, the call is bound by launches on the host, and fewer, larger kernels (the CUDA chunk sizes,
raster.MIN_DENSE_CANDIDATES_CUDA; ``benchmarks/chunk_sizes.py``) or compiling (``--compile``) pay;
where it is most of it, the kernels themselves are the cost. tests/fake_cuda.py counts the same
calls' operations on an emulated GPU (1,806 kernels a 256-view call of the default scene, from
3,368 operations with the views), which this checks on a real one.
"""
import argparse
import os
import statistics
import sys
import time

import torch
from torch.profiler import ProfilerActivity, profile

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
import texrelief as tr  # noqa: E402
from texrelief.bench import standard_views  # noqa: E402


def _device_us(e) -> float:
    """An event's own time on the device, in microseconds (the attribute's name moved across torch
    releases: ``self_device_time_total`` from 2.4, ``self_cuda_time_total`` before)."""
    for name in ("self_device_time_total", "self_cuda_time_total"):
        if hasattr(e, name):
            return float(getattr(e, name))
    return 0.0


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--views", type=int, default=256)
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--compile", action="store_true")
    ap.add_argument("--threads", type=int, default=1,
                    help="torch threads (default 1: on a CPU a call's chunks may render in threads of their "
                         "own, whose operations the profiler does not see)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    dev = torch.device(args.device)
    cuda = dev.type == "cuda"
    scene = tr.Scene(material=tr.Material.preset("stones", device=dev))
    cams = standard_views(args.views, args.size, dev)

    def call():
        if cuda:
            torch.cuda.synchronize(dev)
        t0 = time.perf_counter()
        tr.render(scene, cams, compile=args.compile)
        if cuda:
            torch.cuda.synchronize(dev)
        return time.perf_counter() - t0
    call()  # warm-up (first-call caches, compilation)
    wall = statistics.median(call() for _ in range(args.rounds))
    activities = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if cuda else [])
    with profile(activities=activities) as prof:
        profiled = call()
    events = prof.events()
    # the operations called from Python (not those an operation calls itself)
    aten = sum(1 for e in events if e.name.startswith("aten::") and e.device_type.name == "CPU"
               and (e.cpu_parent is None or not e.cpu_parent.name.startswith("aten::")))
    line = (f"{args.views} views at {args.size}x{args.size} on {dev}, {'compiled' if args.compile else 'eager'}, "
            f"torch {torch.__version__}: {1000 * wall:.1f} ms a call ({args.views / wall:.0f} views/s, median of "
            f"{args.rounds}), {aten} ATen operations in the profiled call ({1000 * profiled:.1f} ms under the profiler)")
    print(line)
    if cuda:
        kernels = [e for e in events if e.device_type.name == "CUDA"]
        busy = sum(_device_us(e) for e in kernels) / 1e6
        print(f"  {len(kernels)} kernels and copies on the GPU, {1000 * busy:.1f} ms of GPU time in them: "
              f"{100 * busy / wall:.0f}% of the call's wall time ({'launch-bound' if busy < 0.5 * wall else 'kernel-bound'})")
        top = {}
        for e in kernels:
            top[e.name] = top.get(e.name, 0.0) + _device_us(e)
        for name, us in sorted(top.items(), key=lambda kv: -kv[1])[:8]:
            print(f"    {us / 1000:8.2f} ms  {name[:100]}")


if __name__ == "__main__":
    main()
