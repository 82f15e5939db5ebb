#!/usr/bin/env bash
# The device check a session lent a GPU runs as one call (the `device` tool's `run`):
#   bash scripts/gpu_session.sh            (OUT: the folder the results go to; default results/gpu)
# 1. the card and the package (installed without dependencies: the machine's torch is used);
# 2. the CUDA tests (pytest -m cuda: every test that runs on CUDA, marked in tests/conftest.py):
#    the CUDA path against the CPU, and what the README states holds on a GPU
#    (tests/test_schedule.py::test_what_holds_on_cuda, tests/test_optimizers.py::test_repeats_bitwise_on_cuda);
# 3. scripts/bench_gpu.py on the 10k- and 50k-node ducks, both schedules at B = 1024, then the
#    README's goal row (50k nodes, B = 4096, float64 and float32), each step time-boxed so that
#    the whole call stays inside one command's 10 minutes. Record the card and the tables in the
#    README ("The GPU benchmark").
set -u
OUT=${OUT:-results/gpu}
mkdir -p "$OUT"
{ nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv; python -c "import torch; print('torch', torch.__version__, 'cuda', torch.version.cuda, torch.cuda.is_available())"; } >"$OUT/card.txt" 2>&1
python -m pip install -q --no-deps -e . >"$OUT/install.txt" 2>&1 || python -m pip install -q -e . >>"$OUT/install.txt" 2>&1
timeout 150 python -m pytest -q -m cuda -rs tests >"$OUT/cuda_tests.txt" 2>&1
echo "cuda tests: exit $?" >>"$OUT/card.txt"
timeout 200 python scripts/bench_gpu.py --nodes 10000,50000 --batches 1024 --dtypes float64 --schedules masked,compact --baseline-seeds 32 --scipy-seeds 1 >"$OUT/bench_schedules.md" 2>&1
timeout 200 python scripts/bench_gpu.py --nodes 50000 --batches 4096 --dtypes float64,float32 --graphs primal,dual --baseline-seeds 32 --scipy-seeds 1 >"$OUT/bench_goal.md" 2>&1
cat "$OUT/card.txt" "$OUT/cuda_tests.txt" "$OUT/bench_schedules.md" "$OUT/bench_goal.md" | tail -80
