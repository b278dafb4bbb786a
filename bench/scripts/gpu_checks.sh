#!/usr/bin/env bash
# One device call (~10 min on an H100) of the measurements still open on the GPU: the torch export on CUDA
# (issue 6), the two low MJX experts at full float32 matmul precision and what that precision costs (issue 3),
# the chunk-latency levers bf16 / batch 1024 (issue 5). Results under $OUT (default runs/gpu_checks).
#   bash bench/scripts/gpu_checks.sh
# needs mujoco==4.0.1 and mujoco-mjx==3.17.0 importable (a machine without registry access: `pip download` the
# cp312 manylinux wheels beside it, then `pip install --no-index --no-deps --target DIR *.whl` and DIR on PYTHONPATH)
set -u
OUT=${OUT:-runs/gpu_checks}; mkdir -p "$OUT"
export PYTHONPATH=${PYTHONPATH:+$PYTHONPATH:}$PWD
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv
python3 -c "import jax, torch; print('jax', jax.__version__, 'torch', torch.__version__, jax.devices())"
step() { local t=$1; shift; echo "== $(date +%T) timeout $t: $*"; local s=$SECONDS; timeout "$t" "$@"; echo "== exit $? in $((SECONDS - s)) s"; }
step 130 python3 bench/export_latency.py --device cuda --modes eager,compile --repeats 100 --out $OUT/export_cuda.json
step 90 python3 bench/export_latency.py --device cuda --modes compile --compile-mode reduce-overhead --repeats 100 --out $OUT/export_cuda_ro.json
step 110 python3 -m tpflow_jax.cli check-experts --backend mjx --episodes 256 --language-only-episodes 16 --batch-size 1700 \
  --suite push_red_cube_mark_a,push_blue_cube_mark_b,push_green_cube_mark_a,push_yellow_cube_mark_b,diag_subsample8_push_red_cube_mark_a,pour_bottle_into_cup_left \
  --json $OUT/check_experts_mjx_push_pour.json
for p in highest default; do
  TPFLOW_SIM_MATMUL_PRECISION=$p step 75 python3 bench/env_throughput.py --batches 4096 --steps 10 --image-sizes 0 --backends mjx --repeats 3 --out $OUT/env_throughput_$p.json
done
step 80 python3 bench/latency.py --calls 200 --budget-s 45 --out $OUT/latency_points.json \
  --points '[{}, {"dtype": "bfloat16"}, {"obs": "rgb"}, {"batch": 1024, "dtype": "bfloat16"}]'
ls -la $OUT
