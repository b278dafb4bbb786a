#!/usr/bin/env bash
# The GPU measurements still open, as two device calls of ~7-9 min each (results under $OUT, default runs/gpu_checks):
#   bash bench/scripts/gpu_checks.sh sim       # issue 3: every task's MJX expert (256 episodes) at full matmul
#                                              # precision with the scene's pair culling; the throughput of culling
#                                              # on / off and of TF32
#   bash bench/scripts/gpu_checks.sh policy    # issue 6: the torch export on CUDA; issue 5: latency levers
#   bash bench/scripts/gpu_checks.sh quick     # ~4 min: culling on / off throughput and the export on CUDA
#   bash bench/scripts/gpu_checks.sh all       # one call of ~10 min: the sim items and the export, most needed first
#                                              # (a shorter timeout keeps what finished: items run in that order)
# needs mujoco==4.0.1 and mujoco-mjx==3.17.0 importable for `sim` (a machine without registry access: `pip download`
# the cp312 manylinux wheels beside it, then `pip install --no-index --no-deps --target DIR *.whl`, DIR on PYTHONPATH)
set -u
PART=${1:?usage: gpu_checks.sh sim|policy|quick|all}
OUT=${OUT:-runs/gpu_checks}; mkdir -p "$OUT"
export PYTHONPATH=${PYTHONPATH:+$PYTHONPATH:}$PWD
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv
python3 -c "import jax, torch; print('jax', jax.__version__, 'torch', torch.__version__, jax.devices())"
step() { local t=$1; shift; echo "== $(date +%T) timeout $t: $*"; local s=$SECONDS; timeout "$t" "$@"; echo "== exit $? in $((SECONDS - s)) s"; }
tput() { step 70 python3 bench/env_throughput.py --batches 4096 --steps 10 --image-sizes 0 --backends mjx --repeats 3 "$@"; }
experts() {
  step 330 python3 -m tpflow_jax.cli check-experts --backend mjx --suite all --episodes 256 --language-only-episodes 16 \
    --batch-size 8192 --json $OUT/check_experts_mjx_all.json
}
export_cuda() { step 130 python3 bench/export_latency.py --device cuda --modes eager,compile,jax --repeats 100 --out $OUT/export_cuda.json; }
export_ro() {
  step 90 python3 bench/export_latency.py --device cuda --modes compile --compile-mode reduce-overhead --repeats 100 \
    --out $OUT/export_cuda_ro.json
}
latency() {
  step 80 python3 bench/latency.py --calls 200 --budget-s 45 --out $OUT/latency_points.json \
    --points '[{}, {"dtype": "bfloat16"}, {"obs": "rgb"}, {"batch": 1024, "dtype": "bfloat16"}]'
}
case $PART in
  sim) experts; tput --out $OUT/env_throughput_cull.json; tput --max-geom-pairs -1 --out $OUT/env_throughput_nocull.json
       TPFLOW_SIM_MATMUL_PRECISION=default tput --out $OUT/env_throughput_tf32.json ;;
  policy) export_cuda; export_ro; latency ;;
  quick) tput --out $OUT/env_throughput_cull.json; export_cuda; tput --max-geom-pairs -1 --out $OUT/env_throughput_nocull.json ;;
  all) experts; tput --out $OUT/env_throughput_cull.json; export_cuda
       tput --max-geom-pairs -1 --out $OUT/env_throughput_nocull.json ;;
  *) echo "gpu_checks.sh: PART=$PART: expected sim, policy, quick or all" >&2; exit 2 ;;
esac
ls -la $OUT
