#!/usr/bin/env bash
# The prepared CUDA check (issue 3, target 7): run it on a machine with a GPU, e.g. through the
# workplace's device tool from the repository root:  bash benchmarks/gpu_check.sh
# It prints views/s of the standard cases (targets 1-3) eager and compiled, then runs the core tests
# on CUDA. Everything it prints also goes to ${OUT:-.}/gpu_check.log. Budget: about 8 minutes; the CPU comparison
# at the end adds about 2 (the device tool stops a call at 600 s: the log keeps what ran before).
set -uo pipefail
LOG="${OUT:-.}/gpu_check.log"
{
  python3 -m pip install -q --no-deps -e . 2>/dev/null || python3 -m pip install -q -e .
  nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
  python3 -c "import torch; print('torch', torch.__version__, 'cuda', torch.version.cuda, torch.cuda.get_device_name(0))"
  timeout 240 python3 -m texrelief bench --device cuda --rounds 10
  timeout 300 python3 -m texrelief bench --device cuda --rounds 10 --compile
  # target 7's views/s at 256x256 wants a batch that fills the GPU: 256 views a call
  timeout 120 python3 -m texrelief bench --device cuda --rounds 10 --case default --case image --views 256
  timeout 200 python3 -m texrelief bench --device cuda --rounds 10 --case default --case image --views 256 --compile
  # target 6 on the GPU: ms/view of one view a call against 32 views in one call (their ratio)
  timeout 90 python3 -m texrelief bench --device cuda --rounds 10 --case default --views 1
  timeout 90 python3 -m texrelief bench --device cuda --rounds 10 --case default --views 32
  timeout 240 python3 -m pytest -q -x tests/test_raster.py tests/test_render.py tests/test_against_reference.py \
      tests/test_antialias.py tests/test_beyond.py --device cuda
  # the lazy heights (huge grids) on CUDA: bit-identical to the stored ones there too
  timeout 120 python3 -m pytest -q -x tests/test_lazy_heights.py -k "not compiled" --device cuda
  # last, on this machine's CPU cores (16): compiled with and without Inductor's cpp.dynamic_threads
  # (texrelief/_compile.py: measured on 2 cores only; a parallel region costs more to start on 16)
  timeout 150 python3 -m texrelief bench --compile --rounds 10 --case default --case image
  TEXRELIEF_DYNAMIC_THREADS=0 timeout 150 python3 -m texrelief bench --compile --rounds 10 --case default --case image
} 2>&1 | tee "$LOG"
