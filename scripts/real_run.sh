#!/usr/bin/env bash
# The real run of issue #7 in one call on the GPU host: generate >= 10K episodes, train VIMA-20M
# on them under a wall-time budget with checkpoints, evaluate briefly, and write the validation
# accuracy curve, the phase wall times and the device into $OUT after EVERY phase (the machine can
# be taken back mid-call). Run from the repository root, after the wheels are installed:
#
#   source .whl/install-wheels.sh && bash scripts/real_run.sh          # GPU, defaults below
#
# CPU smoke test (26 episodes, the 2M model with stand-in encoders, 30 steps; ~7 min here):
#   OUT=/tmp/rr WORK=/tmp/rr_work EPISODES_PER_TASK=2 GEN_ENVS=8 GEN_SECONDS=600 CONFIG=small \
#     TRAIN_STEPS=30 WARMUP=5 BATCH=4 EVAL_EVERY=10 CKPT_EVERY=10 LOG_EVERY=5 WORKERS=2 TINY=1 \
#     TRAIN_SECONDS=900 EVAL_EPISODES=1 EVAL_ENVS=2 EVAL_SECONDS=900 JAX_PLATFORMS=cpu \
#     bash scripts/real_run.sh
#
# Everything is an environment variable (defaults in brackets):
#   OUT [/tmp/real_run/out]  files that come back (5): real_run.log, real_run.json, val_curve.csv,
#                            val_curve.png, real_run_files.tar.gz (train/eval CSVs, curves, configs)
#   WORK [/tmp/real_run]     dataset ($WORK/data) and run dir ($WORK/run); outside the repo, so a
#                            second call on the same warm machine resumes generation (same
#                            arguments) and training (latest checkpoint)
#   PHASES ["gen train eval"]
#   gen:   EPISODES_PER_TASK [770] (x 13 training tasks = 10,010), GEN_ENVS [1024], GEN_QUEUE
#          [the source's default; 4 at 4096 envs: one call of 16,384 requests], GEN_BACKEND
#          [auto: warp on a GPU], GEN_EXECUTOR [auto: physics on a GPU; kinematic is the fallback],
#          GEN_SOURCE [sim], GEN_SECONDS [170]: soft budget (stop after the source call that passes
#          it, shards committed); hard kill at GEN_SECONDS + GEN_GRACE [45]. If that commits no
#          episode, GEN_FALLBACK [kinematic; none = off] is tried into $WORK/data-kinematic for
#          GEN_FALLBACK_SECONDS [120]. Training uses the dataset dir with the most episodes.
#   train: CONFIG [vima_20m], TRAIN_STEPS [3000], WARMUP [200], LR [3e-4], BATCH [128],
#          TRAIN_SECONDS [180] (config.max_train_seconds; then final eval + checkpoint), hard kill
#          at TRAIN_SECONDS + TRAIN_GRACE [60], EVAL_EVERY [200], CKPT_EVERY [500], WORKERS [12],
#          T_BUCKETS ["(8, 16)"], LM_WEIGHTS [auto: pretrained when the MiniLM weights are found
#          (package or cache/minilm), else random], TINY [0: 1 = CPU-test stand-in encoders]
#   eval:  EVAL_LEVELS [L1], EVAL_EPISODES [10] per task, EVAL_ENVS [130: one batch], EVAL_EXECUTOR
#          [kinematic], EVAL_BACKEND [auto], EVAL_SECONDS [120] (hard kill)
set -u
cd "$(dirname "$0")/.."
OUT=${OUT:-/tmp/real_run/out}
WORK=${WORK:-/tmp/real_run}
DATA=$WORK/data
RUN=$WORK/run
PHASES=${PHASES:-gen train eval}
PY=${PYTHON:-python3}
[ -x .venv/bin/python ] && [ -z "${PYTHON:-}" ] && PY=.venv/bin/python  # this checkout's venv
mkdir -p "$OUT" "$WORK"
LOG=$OUT/real_run.log
PHASE_FILE=$WORK/phases.tsv
export PYTHONUNBUFFERED=1 MJX_WARP_ENABLED=${MJX_WARP_ENABLED:-true}
# egl where libEGL exists; the GPU host has none, and import mujoco fails with MUJOCO_GL=egl there
export MUJOCO_GL=${MUJOCO_GL:-$(python3 vimajax/headless.py)}
export JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-/tmp/jax_cache}
export XLA_PYTHON_CLIENT_MEM_FRACTION=${XLA_PYTHON_CLIENT_MEM_FRACTION:-0.6}  # room for Warp

log() { echo "[real_run $(date -u +%T)] $*" | tee -a "$LOG"; }

report() {  # rebuild the small files in $OUT from whatever exists so far
  "$PY" -m train.report --workdir "$RUN" --data "$DATA" --phases "$PHASE_FILE" \
    --eval-dir "$RUN/eval" --out "$OUT" 2>&1 | tee -a "$LOG"
  local files=()
  for f in train.csv eval.csv curves.png config.json summary.json eval/results.md \
           eval/results.json eval/stdout.txt; do
    [ -e "$RUN/$f" ] && files+=("run/$f")
  done
  for f in "$RUN"/eval/*.png; do [ -e "$f" ] && files+=("run/eval/$(basename "$f")"); done
  for f in manifest.json summary.json; do [ -e "$DATA/$f" ] && files+=("data/$f"); done
  [ -e "$PHASE_FILE" ] && files+=("phases.tsv")
  [ ${#files[@]} -gt 0 ] && tar -czf "$OUT/real_run_files.tar.gz" -C "$WORK" "${files[@]}" 2>/dev/null
}

run_phase() {  # run_phase NAME HARD_LIMIT_S CMD...: time it, record it, then report
  local name=$1 limit=$2; shift 2
  log "=== $name (hard limit ${limit}s): $*"
  local t0=$SECONDS
  timeout -s INT -k 20 "$limit" "$@" 2>&1 | grep --line-buffered -v -E '^Module .* took|^I[0-9]{4} ' \
    | tee -a "$LOG"
  local rc=${PIPESTATUS[0]}
  printf '%s\t%s\t%s\n' "$name" "$((SECONDS - t0))" "$rc" >> "$PHASE_FILE"
  log "=== $name done rc=$rc in $((SECONDS - t0)) s"
  report
  return "$rc"
}

gen_phase() {  # gen_phase NAME DIR EXECUTOR SOFT_SECONDS
  # vimajax.gen.generate: max_seconds stops after the source call that passes it with every
  # finished shard committed (the dataset stays incomplete; a rerun with the same arguments resumes
  # it). Only the arguments this version of generate() accepts are passed.
  DATA=$2
  run_phase "$1" $(($4 + ${GEN_GRACE:-45})) "$PY" - "$2" "$3" "$4" <<EOF
import inspect, sys, time
from vimajax import gen
out, executor, seconds = sys.argv[1], sys.argv[2], float(sys.argv[3])
kw = dict(episodes_per_task=${EPISODES_PER_TASK:-770}, num_envs=${GEN_ENVS:-1024},
          backend="${GEN_BACKEND:-auto}", source="${GEN_SOURCE:-sim}", executor=executor,
          max_seconds=seconds, progress=False, queue=${GEN_QUEUE:-None})
ok = inspect.signature(gen.generate).parameters
dropped = sorted(k for k in kw if k not in ok)
if dropped:
  print(f"real_run: this vimajax.gen.generate has no {dropped}; running without them", flush=True)
t0 = time.time()
s = gen.generate(out, **{k: v for k, v in kw.items() if k in ok})
print(f"real_run: gen returned after {time.time() - t0:.0f} s", flush=True)
EOF
}

episodes_in() {  # committed episodes of a dataset dir (0 if none)
  "$PY" -c "import json, sys
try:
  m = json.load(open(sys.argv[1] + '/manifest.json'))
  print(sum(s['num_episodes'] for s in m['shards']))
except (OSError, ValueError, KeyError):
  print(0)" "$1"
}

pick_data() {  # DATA := the dataset dir under $WORK with the most committed episodes
  local best=$WORK/data n=0 d c
  for d in "$WORK"/data "$WORK"/data-*; do
    [ -d "$d" ] || continue
    c=$(episodes_in "$d")
    if [ "$c" -gt "$n" ]; then best=$d; n=$c; fi
  done
  DATA=$best
  log "dataset: $DATA ($n committed episodes)"
}

log "start: OUT=$OUT WORK=$WORK PHASES=$PHASES python=$PY"
{ nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv 2>/dev/null || true
  "$PY" -c "import jax; print('jax', jax.__version__, jax.devices())"; } 2>&1 | tee -a "$LOG"

for phase in $PHASES; do
  case $phase in
  gen)
    GEN_SECONDS=${GEN_SECONDS:-170}
    gen_phase gen "$WORK/data" "${GEN_EXECUTOR:-auto}" "$GEN_SECONDS"
    if [ "$(episodes_in "$WORK/data")" = 0 ] && [ "${GEN_FALLBACK:-kinematic}" != none ] \
       && [ "${GEN_EXECUTOR:-auto}" != "${GEN_FALLBACK:-kinematic}" ]; then
      log "NOTE: no episode committed with executor ${GEN_EXECUTOR:-auto}; falling back to ${GEN_FALLBACK:-kinematic}"
      gen_phase gen-fallback "$WORK/data-${GEN_FALLBACK:-kinematic}" "${GEN_FALLBACK:-kinematic}" \
        "${GEN_FALLBACK_SECONDS:-120}"
    fi
    pick_data
    ;;
  train)
    pick_data
    STEPS=${TRAIN_STEPS:-3000}; WARM=${WARMUP:-200}
    LMW=${LM_WEIGHTS:-auto}
    if [ "$LMW" = auto ]; then
      LMW=$("$PY" -c "from models.language import minilm_path
try:
  print('pretrained' if (minilm_path() / 'model.safetensors').is_file() else 'random')
except FileNotFoundError:
  print('missing')")
    fi
    [ "$LMW" = missing ] && log "WARNING: no MiniLM tokenizer (package or cache/minilm): training will fail"
    [ "$LMW" = random ] && log "NOTE: MiniLM weights not found; the language encoder is RANDOMLY initialised"
    EXTRA=()
    [ "$LMW" = random ] && EXTRA+=(--config.lm.random_init=true)
    if [ "${TINY:-0}" = 1 ]; then
      EXTRA+=(--config.lm.tiny=true --config.model.vit_width=32 --config.model.vit_layers=1
              --config.model.vit_heads=2 --config.model.vit_output_dim=32
              --config.model.bbox_hidden=32 --config.model.dtype=float32)
    fi
    run_phase train $((${TRAIN_SECONDS:-180} + ${TRAIN_GRACE:-60})) "$PY" -m train.bc \
      --config "${CONFIG:-vima_20m}" --workdir "$RUN" \
      --config.dataset="$DATA" --config.allow_incomplete_dataset=true \
      --config.num_train_steps="$STEPS" --config.warmup_steps="$WARM" \
      --config.cosine_steps=$((STEPS > WARM ? STEPS - WARM : 1)) --config.lr="${LR:-3e-4}" \
      --config.batch_size="${BATCH:-128}" --config.max_train_seconds="${TRAIN_SECONDS:-180}" \
      --config.eval_every="${EVAL_EVERY:-200}" --config.checkpoint_every="${CKPT_EVERY:-500}" \
      --config.log_every="${LOG_EVERY:-50}" --config.num_workers="${WORKERS:-12}" \
      --config.t_buckets="${T_BUCKETS:-(8, 16)}" --config.progress=false "${EXTRA[@]}"
    ;;
  eval)
    mkdir -p "$RUN/eval"
    run_phase eval "${EVAL_SECONDS:-120}" bash -c '"$0" -m eval.protocol --levels "$1" --checkpoint "$2" \
      --episodes-per-task "$3" --num-envs "$4" --executor "$5" --backend "$6" --out "$2/eval" \
      | tee "$2/eval/stdout.txt"; exit "${PIPESTATUS[0]}"' "$PY" "${EVAL_LEVELS:-L1}" "$RUN" \
      "${EVAL_EPISODES:-10}" "${EVAL_ENVS:-130}" "${EVAL_EXECUTOR:-kinematic}" "${EVAL_BACKEND:-auto}"
    ;;
  *) log "unknown phase $phase; valid: gen train eval" ;;
  esac
done
log "all phases done; files in $OUT: $(ls "$OUT" | tr '\n' ' ')"
