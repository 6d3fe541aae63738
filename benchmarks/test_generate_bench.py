"""samples/s of ``texrelief generate`` at 256x256 (the built-in spec), against rendering alone.

Run: ``pytest benchmarks/test_generate_bench.py --benchmark-only`` (env ``TEXRELIEF_BENCH_DEVICE=cuda``,
``TEXRELIEF_BENCH_COUNT=N``). Each round renders COUNT samples into a fresh folder in shards of 8;
the materials are made before the timed part. ``extra_info`` holds samples/s, device, torch, threads
and the commit.
"""
import os
import subprocess

import pytest
import torch

pytest.importorskip("webdataset")

from texrelief.data import default_spec, render_samples  # noqa: E402
from texrelief.generate import generate  # noqa: E402

COUNT = int(os.environ.get("TEXRELIEF_BENCH_COUNT", "16"))
DEVICE = torch.device(os.environ.get("TEXRELIEF_BENCH_DEVICE", "cpu"))


def _sync():
    if DEVICE.type == "cuda":
        torch.cuda.synchronize(DEVICE)


@pytest.fixture(scope="module")
def spec():
    s = default_spec()
    assert s.sizes == ((256, 256),)
    render_samples(s, [0, 1], DEVICE)  # warm-up: both presets generated and cached, kernels touched
    _sync()
    return s


def _info(benchmark, what):
    mean = benchmark.stats.stats.mean
    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                                cwd=os.path.dirname(__file__)).stdout.strip()
    except OSError:
        commit = "?"
    benchmark.extra_info.update({"samples_per_s": round(COUNT / mean, 3), "what": what, "count": COUNT,
                                 "size": "256x256", "device": str(DEVICE), "torch": torch.__version__,
                                 "threads": torch.get_num_threads(), "commit": commit})


def test_render_only_256(benchmark, spec):
    """The baseline: the same samples rendered, nothing encoded or written."""
    def run():
        render_samples(spec, range(COUNT), DEVICE)
        _sync()
    benchmark.pedantic(run, rounds=3, warmup_rounds=0)
    _info(benchmark, "render_samples only")


@pytest.mark.parametrize("compress", [True, False], ids=["npz-deflate", "npz-stored"])
def test_generate_256(benchmark, spec, tmp_path_factory, compress):
    def setup():
        return (spec, tmp_path_factory.mktemp("gen"), COUNT), {"shard_size": 8, "device": DEVICE,
                                                               "compress": compress, "progress": False,
                                                               "log": lambda m: None}
    benchmark.pedantic(generate, setup=setup, rounds=3, warmup_rounds=0)
    _info(benchmark, f"generate, shards of 8, npz {'deflate' if compress else 'stored'}")
