#!/usr/bin/env bash
# The GPU measurements still open, one device call each (results under $OUT, default runs/gpu_checks):
#   bash bench/scripts/gpu_checks.sh sim       # ~9 min. issue 3: every task's MJX expert (256 episodes) at full
#                                              # matmul precision with the scene's pair culling; its throughput
#   bash bench/scripts/gpu_checks.sh policy    # ~9 min. issue 6: the torch export on CUDA (eager, JAX beside it,
#                                              # torch.compile, CUDA graphs); issue 5: latency levers (ran on an H200,
#                                              # 2026-12-20: bench/RESULTS.md)
#   bash bench/scripts/gpu_checks.sh quick     # ~8 min: culling on / off throughput and the export eager vs JAX
#   bash bench/scripts/gpu_checks.sh all       # ~9 min: experts, export eager vs JAX, culling throughput
#   bash bench/scripts/gpu_checks.sh focus     # ~5 min: the expert on the push and pour tasks (the two below the bar
#                                              # in the TF32 run) at full precision, throughput at full vs TF32 precision
#                                              # (ran on an H200, 2026-12-20)
#   bash bench/scripts/gpu_checks.sh sweep     # ~9 min. issue 5: folded vs plain cache, ODE steps 1-16, batch 64 /
#                                              # 1024, L = 16 / 1024 for TP-Flow and In-Context, RGB, CFM, Pooled
#   bash bench/scripts/gpu_checks.sh batch     # ~8 min. issue 5: batch 1024 (fp32 / bf16, folded / plain) and In-Context
#                                              # at 1024 since the one-task cache stays unbatched; call_ms at batch 1;
#                                              # each point's chunk with the read leaves (median_ms) and with all
#                                              # (full_args_ms); budget 270 s (2026-12-21: 7 of 8 points fit 230 s);
#                                              # RGB in bf16 since the ResNet follows its weights' dtype.
#                                              # issue 3: env, physics, physics_full, physics_env at 4096 episodes
#   bash bench/scripts/gpu_checks.sh prune     # ~4.5 min. issue 5: the read-leaves chunk against all leaves (median_ms /
#                                              # full_args_ms) at batch 1 / 64 / 1024, RGB, CFM and In-Context, profiled
#                                              # (ran on an H100, 2026-12-22 08:24: all but batch 64 fit its budget)
#   bash bench/scripts/gpu_checks.sh flags     # ~9 min. issue 5: the batch-1 chunk in fp32 and bf16 (bf16 halves the
#                                              # weight reads of the batch-1 matrix-vector kernels, the largest in the
#                                              # 2026-12-22 profile) and the batch-1024 bf16 chunk, in four processes:
#                                              # no flag, cuBLASLt epilogues on, Triton GEMM off, no flag again (one
#                                              # process each differed by up to 14 % on 2026-12-22, so the flag-less
#                                              # runs before and after bound that spread; the first three ran on an
#                                              # H100, 2026-12-25: no flag effect)
#   bash bench/scripts/gpu_checks.sh scene     # ~9 min. issue 3, in the scene of one task (--scene task): env, physics,
#                                              # physics_full and physics_env at 4096 episodes, each traced (where the
#                                              # env's 1.5x over its physics goes); the camera alone (--modes render)
#                                              # at 64x64 / 96x96 there and at 64x64 in the full scene. Ran on an H200,
#                                              # 2026-12-25, all but the physics_env record (bench/RESULTS.md)
#   bash bench/scripts/gpu_checks.sh sweep2    # ~9 min. issue 5: the M sweep (1, 2, 4, 8), L = 256, In-Context batch 64
#   bash bench/scripts/gpu_checks.sh train     # ~8 min. issue 5: train throughput and MFU, batch 64 / 256, state / 96 px (H100,
#                                              # 2026-12-21, H200 2026-12-25: the 96 px batch-256 configuration did
#                                              # not fit its 440 s; `images256` runs it)
#   bash bench/scripts/gpu_checks.sh images    # ~9.5 min. issue 5: train throughput with 224 px images at batch 64, bfloat16
#                                              # (train.compute_dtype) then float32 (~81 GiB expected: needs an H200),
#                                              # traced (224 px at 256 is left out: about 320 GiB in float32 by the CPU
#                                              # compile's memory analysis, more than one card)
#   bash bench/scripts/gpu_checks.sh images256 # ~9.5 min, needs an H200. issue 5: batch 256 with 96 px in float32 (79.85 GiB
#                                              # did not fit an H100) and with 224 px in bfloat16 unchunked (an attempt:
#                                              # the CPU compile's 575 GiB suggests it does not fit; `chunked` ran it in passes)
#   bash bench/scripts/gpu_checks.sh flat      # ~9 min. issue 5: the training step with the per-leaf optimizer update against
#                                              # train.flat_update (clip + AdamW over one raveled vector), batch 64 / 256,
#                                              # state, traced (kernels per step), in two processes on one card; first the
#                                              # profile test that failed once on an H200 (its output kept). Ran on an H100,
#                                              # 2026-12-25: batch 64 only, each process's batch 256 cut by its 285 s step
#                                              # (batch 256 then ran in a call of its own: bench/RESULTS.md)
#   bash bench/scripts/gpu_checks.sh mixed     # ~9.8 min. issue 5: the batch-256 training step in bfloat16 (train.compute_dtype)
#                                              # and in float32, state, traced, one process each; then 96 px at batch 256
#                                              # in bfloat16. Ran at 4713ecd on an H100 (2026-12-25, bench/RESULTS.md), before
#                                              # the embedding tables stayed float32 and the max pool lost its scatter
#   bash bench/scripts/gpu_checks.sh cmdbuf    # ~9 min. issue 5: the batch-1 (fp32, bf16) and batch-1024 (bf16) chunks with
#                                              # XLA's default command buffers, with none, and with the ODE loop captured and
#                                              # unrolled into one graph; then traced with the graphs kept (the profiles so
#                                              # far ran op by op: XLA turns its graphs off under the profiler)
#   bash bench/scripts/gpu_checks.sh chunked   # ~7 min. issue 5: the batch-256 state step in bfloat16, then 224 px at batch 256
#                                              # and 64 in bfloat16 with model.obs.image_chunk=1024 (19.2 / 14.4 GiB), traced.
#                                              # Ran on an H200, 2026-12-25 (bench/RESULTS.md), then the float32 state step alone
#   bash bench/scripts/gpu_checks.sh graphs    # ~5 min. issue 5: the unrolled ODE with and without XLA command buffers
#                                              # (ran on an H200, 2026-12-20: no gain; the RGB points did not fit)
# `batch` and `train` also trace each configuration (`--profile`, traces left in /tmp; each record's "profile"
# summary: kernels per call, device busy fraction, the top kernels).
# Items run in the order listed and each rewrites its JSON after every record ("complete": false until the
# end), so a call cut short keeps what finished. Each step prints its exit code (124: its timeout). Set TPFLOW_GIT_COMMIT=<sha> when the
# tree is a copy with a stale .git (the device machine's is), so the JSON records name the right commit.
# Observed on an H200 (2026-12-19): torch.compile of the paper-size chunk takes > 130 s there, and one
# env_throughput config at 4096 episodes did not finish within 80 s; the timeouts below allow for both.
# needs mujoco==4.0.1 and mujoco-mjx==3.17.0 importable for `sim` (a machine without registry access: `pip download`
# the cp312 manylinux wheels beside it, then `pip install --no-index --no-deps --target DIR *.whl`, DIR on PYTHONPATH)
set -u
PART=${1:?usage: gpu_checks.sh sim|policy|quick|all|focus|sweep|batch|prune|flags|scene|sweep2|train|images|images256|flat|mixed|chunked|cmdbuf|graphs}
OUT=${OUT:-runs/gpu_checks}; mkdir -p "$OUT"
export PYTHONPATH=${PYTHONPATH:+$PYTHONPATH:}$PWD
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv
python3 -c "import jax, torch; print('jax', jax.__version__, 'torch', torch.__version__, jax.devices())"
step() { local t=$1; shift; echo "== $(date +%T) timeout $t: $*"; local s=$SECONDS; timeout "$t" "$@"; echo "== exit $? in $((SECONDS - s)) s"; }
tput() {  # tput TIMEOUT EPISODES ARGS...
  local t=$1 b=$2; shift 2
  step "$t" python3 bench/env_throughput.py --batches "$b" --steps 10 --image-sizes 0 --backends mjx --repeats 3 "$@"
}
experts() {  # experts TIMEOUT SUITE BATCH JSON [ARGS...]
  step "$1" python3 -m tpflow_jax.cli check-experts --backend mjx --suite "$2" --episodes 256 --language-only-episodes 16 \
    --batch-size "$3" --json "$OUT/$4" "${@:5}"
}
scene() {
  tput 330 4096 --scene task --profile /tmp/tpflow_profile_env --out $OUT/env_throughput_task_4096_profiled.json
  tput 150 4096 --image-sizes 64,96 --modes render --scene task --out $OUT/env_throughput_task_render_4096.json
  tput 150 4096 --image-sizes 64 --modes render --out $OUT/env_throughput_full_render_4096.json
}
experts_all() { experts 330 all 8192 check_experts_mjx_all.json; }
PUSH_POUR=push_red_cube_mark_a,push_blue_cube_mark_b,push_green_cube_mark_a,push_yellow_cube_mark_b,\
diag_subsample8_push_red_cube_mark_a,pour_bottle_into_cup_left,pour_bottle_into_cup_right
focus() {
  experts 150 $PUSH_POUR 2048 check_experts_mjx_push_pour.json
  tput 130 2048 --out $OUT/env_throughput_2048_highest.json
  TPFLOW_SIM_MATMUL_PRECISION=default tput 130 2048 --out $OUT/env_throughput_2048_tf32.json
}
export_cuda() {  # export_cuda TIMEOUT JSON ARGS...
  local t=$1 json=$2; shift 2
  step "$t" python3 bench/export_latency.py --device cuda --repeats 100 --out "$OUT/$json" "$@"
}
export_jax() { export_cuda 60 export_cuda_eager_jax.json --modes eager,jax; }
export_compile() { export_cuda 240 export_cuda.json --modes eager,jax,compile; }
export_ro() { export_cuda 200 export_cuda_ro.json --modes compile --compile-mode reduce-overhead; }
points() {  # points TIMEOUT BUDGET_S JSON POINTS [ARGS...]: bench/latency.py on the given points, 200 calls each
  local t=$1 budget=$2 json=$3 grid=$4; shift 4
  step "$t" python3 bench/latency.py --calls 200 --budget-s "$budget" --out "$OUT/$json" --points "$grid" "$@"
}
latency() {
  points 80 45 latency_points.json '[{}, {"dtype": "bfloat16"}, {"obs": "rgb"}, {"batch": 1024, "dtype": "bfloat16"}]'
}
# 55-75 s per point on an H200 (2026-12-20), before points of one model config shared its parameters
# (params_reused; stage_s says where a point's time goes). Points sharing the default model come first.
SWEEP='[{}, {"fold": false}, {"ode_steps": 1}, {"ode_steps": 2}, {"ode_steps": 4}, {"ode_steps": 16},
{"batch": 1024, "dtype": "bfloat16"}, {"batch": 1024, "dtype": "bfloat16", "fold": false}, {"batch": 64},
{"method": "incontext"}, {"context_len": 16}, {"method": "incontext", "context_len": 16}, {"context_len": 1024},
{"method": "incontext", "context_len": 1024}, {"obs": "rgb"}, {"obs": "rgb", "fold": false}, {"method": "cfm"},
{"method": "pooled"}]'
BATCH='[{}, {"obs": "rgb", "dtype": "bfloat16"}, {"batch": 1024}, {"batch": 1024, "fold": false}, {"batch": 1024, "dtype": "bfloat16"},
{"batch": 1024, "dtype": "bfloat16", "fold": false}, {"method": "incontext", "batch": 1024}, {"method": "cfm"}]'
SWEEP2='[{"num_prototypes": 1}, {"num_prototypes": 2}, {"num_prototypes": 4}, {"num_prototypes": 8},
{"context_len": 256}, {"method": "incontext", "context_len": 256}, {"method": "incontext", "batch": 64}]'
sweep() {  # sweep JSON POINTS
  points 540 470 "$1" "$2"
}
COMMAND_BUFFERS="--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,WHILE,CONDITIONAL \
--xla_gpu_graph_min_graph_size=1"
GRAPH_POINTS='[{}, {"unroll": true}, {"obs": "rgb", "unroll": true}, {"obs": "rgb"}]'
graphs() {
  points 150 110 latency_unroll.json "$GRAPH_POINTS"
  XLA_FLAGS="${XLA_FLAGS:+$XLA_FLAGS }$COMMAND_BUFFERS" points 150 110 latency_unroll_command_buffers.json "$GRAPH_POINTS"
}
profiled() {  # profiled TIMEOUT BUDGET_S JSON POINTS: latency points, each chunk also traced (--profile)
  points "$@" --profile /tmp/tpflow_profile_latency
}
PRUNE_POINTS='[{}, {"batch": 1024, "dtype": "bfloat16"}, {"obs": "rgb", "dtype": "bfloat16"}, {"method": "cfm"},
{"method": "incontext"}, {"batch": 64}]'
FLAG_POINTS='[{}, {"dtype": "bfloat16"}, {"batch": 1024, "dtype": "bfloat16"}]'
flagged() {  # flagged XLA_FLAG JSON: FLAG_POINTS in a process with one more XLA flag ("" for none)
  XLA_FLAGS="${XLA_FLAGS:+$XLA_FLAGS }$1" points 135 115 "$2" "$FLAG_POINTS"
}
xla_flags() {  # the batch-1 and batch-1024 chunks under XLA flags that change how matmuls and their epilogues are
  # emitted, between two processes without a flag
  flagged "" latency_flags_none_before.json
  flagged --xla_gpu_enable_cublaslt=true latency_flags_cublaslt.json
  flagged --xla_gpu_enable_triton_gemm=false latency_flags_no_triton_gemm.json
  flagged "" latency_flags_none_after.json
}
# XLA replays command buffers (CUDA graphs) only when no profiler is active (XLA's command_buffer_thunk.cc), so the
# traced runs so far saw op-by-op launches. Four processes: XLA's defaults, command buffers off, the ODE's while loop
# captured and unrolled into the graph (flags of upstream XLA's command-buffer guide, all parsed by jaxlib 0.10.2),
# and the defaults traced with the graphs kept.
CMDBUF_OFF="--xla_gpu_enable_command_buffer="
CMDBUF_LOOP="--xla_gpu_enable_command_buffer=+WHILE --xla_gpu_command_buffer_unroll_loops=true"
cmdbuf() {
  flagged "" latency_cmdbuf_default.json
  flagged "$CMDBUF_OFF" latency_cmdbuf_off.json
  flagged "$CMDBUF_LOOP" latency_cmdbuf_while_unrolled.json
  XLA_FLAGS="${XLA_FLAGS:+$XLA_FLAGS }--xla_enable_command_buffers_during_profiling=true" \
    profiled 135 115 latency_cmdbuf_traced.json "$FLAG_POINTS"
}
train_bench() {  # train_bench TIMEOUT JSON ARGS...: bench/train_throughput.py, each configuration traced
  local t=$1 json=$2; shift 2
  step "$t" python3 bench/train_throughput.py --profile /tmp/tpflow_profile_train --out "$OUT/$json" "$@"
}
train_speed() { train_bench 440 train_throughput.json --batches 64,256 --obs state,rgb96 --steps 10 --repeats 5; }
train_images() {  # 224 px at batch 64 in bfloat16, then in float32 (~81 GiB expected: needs an H200)
  train_bench 250 train_throughput_rgb224_64_bf16.json --batches 64 --obs rgb224 --steps 5 --repeats 3 \
    --set train.compute_dtype=bfloat16
  train_bench 330 train_throughput_rgb224_64.json --batches 64 --obs rgb224 --steps 5 --repeats 3
}
train_images_256() {  # batch 256 on an H200: 96 px in float32 (79.85 GiB did not fit an H100), 224 px in bfloat16
  # (float32: about 320 GiB; bfloat16 unchunked: 575 GiB in the CPU compile's analysis, 0.29-0.37x of which the GPU
  # needed for the chunked 224 px steps, so likely more than the card: an attempt)
  train_bench 270 train_throughput_rgb96_256.json --batches 256 --obs rgb96 --steps 5 --repeats 3
  train_bench 300 train_throughput_rgb224_256_bf16.json --batches 256 --obs rgb224 --steps 3 --repeats 2 \
    --set train.compute_dtype=bfloat16
}
train_bf16_256() {  # train_bf16_256 TIMEOUT: the paper config's batch-256 state step in bfloat16
  train_bench "$1" train_throughput_bf16_256.json --batches 256 --obs state --steps 10 --repeats 3 \
    --set train.compute_dtype=bfloat16
}
train_mixed() {  # train.compute_dtype=bfloat16 against float32 at batch 256, state (one process each), then 96 px
  # at batch 256 in bfloat16 (on an H200 on 2026-12-25 the first bf16 process was still running at 130 s, where an
  # H100 took 99 s: the timeouts leave room for that)
  train_bf16_256 175
  train_bench 175 train_throughput_fp32_256.json --batches 256 --obs state --steps 10 --repeats 3
  train_bench 235 train_throughput_rgb96_256_bf16.json --batches 256 --obs rgb96 --steps 5 --repeats 3 \
    --set train.compute_dtype=bfloat16
}
train_chunked() {  # bf16 at batch 256 after the scatter fixes; 224 px with the ResNet in passes of 1024 images
  train_bf16_256 150
  train_bench 260 train_throughput_rgb224_256_bf16_chunk1024.json --batches 256 --obs rgb224 --steps 3 --repeats 2 \
    --set train.compute_dtype=bfloat16 --set model.obs.image_chunk=1024
  train_bench 170 train_throughput_rgb224_64_bf16_chunk1024.json --batches 64 --obs rgb224 --steps 3 --repeats 3 \
    --set train.compute_dtype=bfloat16 --set model.obs.image_chunk=1024
}
train_flat() {
  JAX_PLATFORMS=cuda step 60 python3 -m pytest -q -p no:cacheprovider tests/test_bench.py -k profile_call 2>&1 | tee "$OUT/test_profile_call.txt"
  train_bench 285 train_throughput_tree_update.json --batches 64,256 --obs state --steps 10 --repeats 5
  train_bench 285 train_throughput_flat_update.json --batches 64,256 --obs state --steps 10 --repeats 5 \
    --set train.flat_update=true
}
case $PART in
  sim) experts_all; tput 200 4096 --out $OUT/env_throughput_cull.json ;;
  policy) export_compile; export_ro; latency ;;
  quick) tput 200 4096 --out $OUT/env_throughput_cull.json; export_jax
         tput 200 4096 --max-geom-pairs -1 --out $OUT/env_throughput_nocull.json ;;
  all) experts_all; export_jax; tput 150 4096 --out $OUT/env_throughput_cull.json ;;
  focus) focus ;;
  sweep) sweep latency_sweep.json "$SWEEP" ;;
  batch) profiled 340 270 latency_batch.json "$BATCH"
         tput 200 4096 --out $OUT/env_throughput_split.json ;;
  prune) profiled 300 240 latency_prune.json "$PRUNE_POINTS" ;;
  flags) xla_flags ;;
  scene) scene ;;
  sweep2) sweep latency_sweep2.json "$SWEEP2" ;;
  train) train_speed ;;
  images) train_images ;;
  flat) train_flat ;;
  mixed) train_mixed ;;
  chunked) train_chunked ;;
  cmdbuf) cmdbuf ;;
  images256) train_images_256 ;;
  graphs) graphs ;;
  *) echo "gpu_checks.sh: PART=$PART: expected sim, policy, quick, all, focus, sweep, batch, prune, flags, scene, sweep2, train, images, images256, flat, mixed, chunked, cmdbuf or graphs" >&2; exit 2 ;;
esac
ls -la $OUT
