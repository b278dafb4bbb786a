#!/usr/bin/env bash
# The paper's tables from our runs on the GPU machine, one phase per call (each well under the
# 10-minute command limit; every phase resumes where an interrupted one stopped).
#
#   bash bench/scripts/reproduce_gpu.sh demos                 # source demos, 64px RGB, MJX (gen-demos, resumable)
#   bash bench/scripts/reproduce_gpu.sh heldout               # held-out support pools of the eval suite
#   bash bench/scripts/reproduce_gpu.sh train CONFIG...       # e.g. train sim_tpflow sim_cfm (resumes)
#   bash bench/scripts/reproduce_gpu.sh eval CONFIG...        # closed-loop few-shot eval, MJX
#   bash bench/scripts/reproduce_gpu.sh ode CONFIG            # ODE-step sweep: --ode-steps 1 2 4 8 16 evaluated
#                                                             # side by side, compared in RUNS/ode_CONFIG/compare
#   bash bench/scripts/reproduce_gpu.sh compare               # tables + plots over every eval run
#   bash bench/scripts/reproduce_gpu.sh prepare CONFIG...     # demos, then the configs trained concurrently on
#                                                             # the card (held-out pools alongside)
#   bash bench/scripts/reproduce_gpu.sh evaluate CONFIG...    # the configs evaluated concurrently, then compare
#   bash bench/scripts/reproduce_gpu.sh session CONFIG...     # prepare then evaluate, in ONE call
#   bash bench/scripts/reproduce_gpu.sh all                   # everything in order (for a long session)
#
# Methods: sim_tpflow sim_cfm sim_pooled sim_incontext (main table); sim_no_structured (= M 1)
# sim_no_reverse sim_no_prior sim_no_gate sim_no_contrastive sim_concat (ablations); sim_tpflow_m2
# sim_tpflow_m4 sim_tpflow_m8 (M sweep; M 6 is sim_tpflow). The ODE-step sweep 1 2 4 8 16 re-evaluates
# a checkpoint with --ode-steps (the step count is an inference-time choice), with its own 8-step run so
# that every point shares SHOTS / QUERIES / SEEDS (2026-12-22, one H100: five evaluations side by side at
# SHOTS=1,4 QUERIES=16 took 227 s).
# Every phase appends "phase<TAB>args<TAB>seconds<TAB>exit code" to $RUNS/timings.tsv.
# The device machine is handed back 30 s after a call (a warm one keeps the ignored runs/ between calls), so
# `session`, or `prepare` and `evaluate` in two back-to-back calls, is the unit of one allowance:
# set STEPS (train.steps of every config, the same budget for all) and TRAIN_S (a wall-clock cap per
# training call, `train --max-seconds`) so that demos + training (+ evaluation) fit the call.
# Knobs (environment): RUNS (runs/gpu), DATA (runs/data: ignored, so a warm device machine keeps it between calls), SUITE (representative,diagnostic tasks: "paper"),
# QUERIES (128), SEEDS (3), SHOTS (1,2,4,6), BATCH (2048), EPISODES (64 demos per source task),
# BACKEND (mjx; host runs the same phases on a CPU, for a smoke test), SOURCE (gen-demos suite of the
# training demos: source), STEPS, TRAIN_S, SET (more "FIELD=VALUE" overrides for training, spaces between).
set -u
cd "$(dirname "$0")/../.."
RUNS=${RUNS:-runs/gpu}
DATA=${DATA:-runs/data}
SUITE=${SUITE:-paper}
QUERIES=${QUERIES:-128}
SEEDS=${SEEDS:-3}
SHOTS=${SHOTS:-1,2,4,6}
BATCH=${BATCH:-2048}
EPISODES=${EPISODES:-64}
BACKEND=${BACKEND:-mjx}
SOURCE=${SOURCE:-source}
STEPS=${STEPS:-}
TRAIN_S=${TRAIN_S:-}
SET=${SET:-}
PY=${PYTHON:-python3}
SOURCE_DEMOS=$DATA/sim_source_rgb64
HELDOUT=$DATA/heldout_rgb64_$SUITE
MAIN="sim_tpflow sim_cfm sim_pooled sim_incontext"
ABLATIONS="sim_no_structured sim_no_reverse sim_no_prior sim_no_gate sim_no_contrastive sim_concat"
M_SWEEP="sim_tpflow_m2 sim_tpflow_m4 sim_tpflow_m8"

timed() {  # timed PHASE ARGS -- COMMAND...
  local phase=$1 what=$2; shift 3
  mkdir -p "$RUNS"
  local start=$(date +%s%N)
  echo "== $phase $what: $*"
  "$@"
  local code=$?
  local end=$(date +%s%N)
  awk -v p="$phase" -v w="$what" -v s="$start" -v e="$end" -v c="$code" \
    'BEGIN { printf "%s\t%s\t%.1f\t%d\n", p, w, (e - s) / 1e9, c }' >> "$RUNS/timings.tsv"
  echo "== $phase $what: exit $code, $(awk -v s="$start" -v e="$end" 'BEGIN { printf "%.1f", (e - s) / 1e9 }') s"
  return $code
}

phase_demos() {
  timed demos "$SOURCE" -- $PY -m tpflow_jax.cli gen-demos --suite "$SOURCE" --episodes-per-task "$EPISODES" \
    --image-size 64 --backend "$BACKEND" --batch-size 4096 --shard-size 64 --out "$SOURCE_DEMOS" --resume
}

phase_heldout() {
  timed heldout "$SUITE" -- $PY -c "
from envs.cpu_mjx import pin_to_one_core
if '$BACKEND' == 'mjx':
    pin_to_one_core('the held-out pools (--backend mjx)')  # a no-op on a GPU machine
from envs.sim import EnvConfig
from tpflow_jax.eval import suites
from tpflow_jax.eval.support import ensure_heldout
shots = [int(k) for k in '$SHOTS'.split(',')]
r = ensure_heldout('$HELDOUT', suites.eval_tasks('$SUITE'), EnvConfig(image_size=64), 2 * max(shots), backend='$BACKEND',
                   seed=0, batch_size=4096)
print('held-out pools:', r['successful'])"
}

train_args() {  # the train command of config $1 (SET, STEPS and TRAIN_S applied)
  local args=(--config "$1" --workdir "$RUNS/$1" --set "data.root=$SOURCE_DEMOS")
  for kv in $SET ${STEPS:+train.steps=$STEPS}; do args+=(--set "$kv"); done
  [ -n "$TRAIN_S" ] && args+=(--max-seconds "$TRAIN_S")
  echo "${args[@]}"
}

phase_train() {
  for c in "$@"; do
    timed train "$c" -- $PY -m tpflow_jax.cli train $(train_args "$c") || return
  done
}

eval_one() {  # eval_one CONFIG OUT_DIR [extra args]
  local c=$1 out=$2; shift 2
  timed eval "$(basename "$out")" -- $PY -m tpflow_jax.cli eval --checkpoint "$RUNS/$c" --suite "$SUITE" --shots "$SHOTS" \
    --queries "$QUERIES" --seeds "$SEEDS" --backend "$BACKEND" --batch-size "$BATCH" --demos "$HELDOUT" \
    --out "$out" "$@"
}

phase_eval() {
  for c in "$@"; do eval_one "$c" "$RUNS/eval/$c" || return; done
}

phase_ode() {  # the ODE-step sweep of one checkpoint, its five evaluations side by side, then their comparison
  local c=${1:-sim_tpflow}
  local dir=$RUNS/ode_$c steps="1 2 4 8 16" runs=()
  export XLA_PYTHON_CLIENT_PREALLOCATE=false
  mkdir -p "$RUNS/logs"
  for n in $steps; do
    eval_one "$c" "$dir/${c}_ode$n" --ode-steps "$n" > "$RUNS/logs/eval_${c}_ode$n.log" 2>&1 &
    runs+=("$dir/${c}_ode$n/")
  done
  wait
  tail -n 2 "$RUNS"/logs/eval_"${c}"_ode*.log
  timed compare "ode_$c" -- $PY -m tpflow_jax.cli compare "${runs[@]}" --out "$dir/compare"
}

phase_compare() {
  timed compare all -- $PY -m tpflow_jax.cli compare "$RUNS"/eval/*/ --out "$RUNS/compare"
}

phase_prepare() {  # demos, then the configs trained side by side on the card, the held-out pools alongside
  export XLA_PYTHON_CLIENT_PREALLOCATE=false  # several JAX processes share the GPU's memory
  phase_demos || return
  mkdir -p "$RUNS/logs"
  phase_heldout > "$RUNS/logs/heldout.log" 2>&1 &
  for c in "$@"; do
    timed train "$c" -- $PY -m tpflow_jax.cli train $(train_args "$c") > "$RUNS/logs/train_$c.log" 2>&1 &
  done
  wait
  tail -n 3 "$RUNS"/logs/*.log
  # A run that --max-seconds stopped short says so. The same `prepare` command resumes them all, side by side
  # (demos and held-out pools are skipped when present). Several `train CONFIG` calls started at once fail:
  # each would preallocate most of the card's memory (2026-12-22: two of four ran out of memory).
}

phase_evaluate() {  # the configs evaluated side by side on the card, then compare
  export XLA_PYTHON_CLIENT_PREALLOCATE=false
  mkdir -p "$RUNS/logs"
  for c in "$@"; do eval_one "$c" "$RUNS/eval/$c" > "$RUNS/logs/eval_$c.log" 2>&1 & done
  wait
  tail -n 3 "$RUNS"/logs/eval_*.log
  phase_compare
}

case "${1:-}" in
  demos) phase_demos ;;
  heldout) phase_heldout ;;
  train) shift; phase_train "$@" ;;
  eval) shift; phase_eval "$@" ;;
  ode) shift; phase_ode "$@" ;;
  compare) phase_compare ;;
  prepare) shift; phase_prepare "$@" ;;
  evaluate) shift; phase_evaluate "$@" ;;
  session) shift; phase_prepare "$@" && phase_evaluate "$@" ;;
  all) phase_demos && phase_heldout && phase_train $MAIN $ABLATIONS $M_SWEEP && phase_eval $MAIN $ABLATIONS $M_SWEEP \
       && phase_ode sim_tpflow && phase_compare ;;
  *) sed -n '2,32p' "$0"; exit 2 ;;
esac
