#!/usr/bin/env bash
# Issue 8 in one device call on a multi-GPU machine (nvidia-h100-x8 or any multi-GPU kind):
#
#   OUT=/path bash bench/scripts/multigpu.sh
#
# 1. training throughput of the paper config at per-device batch 64 (state and 96px RGB) on 1, 2, 4
#    and 8 GPUs (those present), with scaling efficiency (bench/train_throughput.py --devices);
# 2. evaluation episodes/s of the MJX closed loop on 1 and N GPUs (bench/eval_throughput.py --devices);
# 3. the loss curve of a fixed short run (paper config, fake data, STEPS steps, global batch 64) on
#    1 GPU against N GPUs, and the N-GPU checkpoint restored on 1 GPU against the same checkpoint
#    restored on N (bench/multigpu_check.py).
# NCCL keeps NVLink multicast off (NCCL_NVLS_ENABLE=0), as the GPU machines require.
# Knobs: OUT (bench/results/multigpu), STEPS (60), EVAL_BATCH (1024).
set -u
cd "$(dirname "$0")/../.."
export NCCL_NVLS_ENABLE=0
OUT=${OUT:-bench/results/multigpu}
STEPS=${STEPS:-60}
EVAL_BATCH=${EVAL_BATCH:-1024}
mkdir -p "$OUT"
N=$(python3 -c "import jax; print(jax.device_count())")
COUNTS=$(python3 -c "print(','.join(str(n) for n in (1, 2, 4, 8) if n <= $N))")
echo "devices: $N; counts: $COUNTS"
python3 bench/train_throughput.py --config tpflow --batches 64 --obs state,rgb96 --devices "$COUNTS" --steps 10 \
    --out "$OUT/train_scaling.json" 2>&1 | tail -n 20
python3 bench/eval_throughput.py --config sim_tpflow --obs state --batches "$EVAL_BATCH" --devices "1,$N" \
    --out "$OUT/eval_scaling.json" 2>&1 | tail -n 8
RUN="$OUT/runs"
rm -rf "$RUN"
for side in one many; do
    if [ $side = one ]; then vis=0; else vis=$(python3 -c "print(','.join(map(str, range($N))))"); fi
    CUDA_VISIBLE_DEVICES=$vis python3 -m tpflow_jax.cli train --config tpflow --steps "$STEPS" --workdir "$RUN/$side" \
        --set data.source=fake --set train.log_every=5 --set train.checkpoint_every="$STEPS" > "$RUN.$side.log" 2>&1 \
        || { echo "train on $side failed:"; tail -n 20 "$RUN.$side.log"; }
done
python3 bench/multigpu_check.py losses "$RUN/one" "$RUN/many" | tee "$OUT/losses.json"
CUDA_VISIBLE_DEVICES=0 python3 bench/multigpu_check.py digest "$RUN/many" | tee "$OUT/restore_one.json"
python3 bench/multigpu_check.py digest "$RUN/many" | tee "$OUT/restore_many.json"
