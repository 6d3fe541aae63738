"""samples/s of ``texrelief generate`` at 256x256 (the built-in spec), against rendering alone.

Run ``pytest benchmarks/test_generate_bench.py --benchmark-only`` (conftest.py: device, threads;
``TEXRELIEF_BENCH_COUNT`` samples per round, default 16). Each round renders the samples into a
fresh folder in shards of 8; the materials are made before the timed part. ``extra_info`` holds
``samples_per_s`` (from the median) and the machine record. The encoding threads of ``generate``
want a core of their own: compare threads1 with threads2 on a 2-core machine.
``TEXRELIEF_BENCH_COMPILE=1`` adds the ``compile=True`` variants (``generate --compile``),
compiled in an untimed first round (at the round's thread count: Inductor compiles for it).
"""
import os

import pytest

pytest.importorskip("webdataset")

from conftest import COMPILE, DEVICE, machine_info, sync  # noqa: E402
from texrelief.data import default_spec, render_samples  # noqa: E402
from texrelief.generate import generate  # noqa: E402

COUNT = int(os.environ.get("TEXRELIEF_BENCH_COUNT", "16"))


@pytest.fixture(scope="module")
def spec():
    s = default_spec()
    assert s.sizes == ((256, 256),)
    for i in range(8):  # warm-up: both presets generated and cached (samples 0..7 use both)
        render_samples(s, [i], DEVICE)
    sync()
    return s


def _record(benchmark, threads, what):
    med = benchmark.stats.stats.median
    benchmark.extra_info.update(machine_info(threads))
    benchmark.extra_info.update({"what": what, "samples": COUNT, "size": "256x256",
                                 "samples_per_s": COUNT / med, "ms_per_sample": 1000 * med / COUNT})


@pytest.mark.parametrize("compile_", COMPILE, ids=lambda c: "compiled" if c else "eager")
def test_render_only_256(benchmark, threads, spec, compile_):
    """The baseline: the same samples rendered, nothing encoded or written."""
    def run():
        render_samples(spec, range(COUNT), DEVICE, compile=compile_)
        sync()
    benchmark.pedantic(run, rounds=3, iterations=1, warmup_rounds=int(compile_))
    _record(benchmark, threads, "render_samples only" + (", compiled" if compile_ else ""))


@pytest.mark.parametrize("compile_", COMPILE, ids=lambda c: "compiled" if c else "eager")
@pytest.mark.parametrize("compress", [True, False], ids=["npz-deflate", "npz-stored"])
def test_generate_256(benchmark, threads, spec, tmp_path_factory, compress, compile_):
    def setup():
        return (spec, tmp_path_factory.mktemp("gen"), COUNT), {"shard_size": 8, "device": DEVICE,
                                                               "compress": compress, "progress": False,
                                                               "log": lambda m: None, "compile": compile_}
    benchmark.pedantic(generate, setup=setup, rounds=3, iterations=1, warmup_rounds=int(compile_))
    _record(benchmark, threads, f"generate, shards of 8, npz {'deflate' if compress else 'stored'}"
            + (", compiled" if compile_ else ""))
