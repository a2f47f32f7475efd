#!/usr/bin/env bash
# The GPU measurements, in named stages, for one lease of the device machine (see BENCHMARKS.md).
#
#   source .whl/install-wheels.sh && bash benchmarks/gpu_suite.sh world prim
#
# Each stage runs under its own time limit and appends its output to $OUT/log.txt; after each
# stage benchmarks/results.csv is copied to $OUT and the small artifacts (tables, curves) are
# packed into $OUT/artifacts.tar.gz, so whatever finished comes back even if the machine is taken
# back mid-call. Stage limits are in seconds and can be overridden: LIMIT_world=200 bash ...
set -u
export OUT=${OUT:-/tmp/out}
export ART=${ART:-/tmp/artifacts}
mkdir -p "$OUT" "$ART"
export MJX_WARP_ENABLED=true PYTHONUNBUFFERED=1
# a stage cut by its limit gets SIGABRT first, so faulthandler prints where each Python thread
# was (session 18: a stage printed nothing for 200 s, and whether it was compiling or stepping
# stayed open)
export PYTHONFAULTHANDLER=1
# egl where libEGL exists, else osmesa, else classic GL off (vimajax/headless.py): the GPU host has
# no libEGL, and import mujoco fails with MUJOCO_GL=egl there. Warp rendering needs no GL.
export MUJOCO_GL=${MUJOCO_GL:-$(python3 vimajax/headless.py)}
export XLA_PYTHON_CLIENT_MEM_FRACTION=${XLA_PYTHON_CLIENT_MEM_FRACTION:-0.6}  # room for Warp's own buffers
export JAX_COMPILATION_CACHE_DIR=/tmp/jax_cache
# EXTRA_XLA_FLAGS, if set, is appended to XLA_FLAGS, e.g. --xla_gpu_autotune_level=0 to try a
# shorter compile of the simulator programs (gen compile + first batch was 119.6 s at 4096 envs)
export XLA_FLAGS="${XLA_FLAGS:-}${EXTRA_XLA_FLAGS:+ $EXTRA_XLA_FLAGS}"
# VIMAJAX_GRAPH_MODE (auto|warp|jax|none), if set, is the CUDA-graph capture mode of every World
# built without an explicit one (vimajax/world.py): pick it with the primprobe stage.

stage_env() {
  nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv
  python3 -c "import jax, mujoco, warp; print(jax.__version__, jax.devices(), mujoco.__version__, warp.__version__)"
}
stage_world() {
  python3 -m vimajax.sample_render --renderer warp --out "$ART/images" --num-envs 4 --settle 60
  python3 -m benchmarks.world --backend warp --num-envs "${WORLD_ENVS:-256,1024,4096,16384}" --render warp \
    ${RENDER_PROFILE:+--render-profile}
}
stage_worldjax() { python3 -m benchmarks.world --backend jax --num-envs "${WORLDJAX_ENVS:-1024,4096}" --render none; }
# After primprobe, PRIM_MODE, PRIM_GRAPH, PRIM_LANES and PRIM_ROUNDS default to its pick
# (/tmp/prim_choice: "<graph> <mode> <lanes> <rounds 0|1>").
stage_prim() {
  read -r pick_graph pick_mode pick_lanes pick_rounds < <(cat /tmp/prim_choice 2>/dev/null || echo "auto lockstep auto 0")  # the stream stalled on the H100 (session 16)
  local lanes=${PRIM_LANES:-${pick_lanes:-auto}} rounds=${PRIM_ROUNDS:-${pick_rounds:-0}}
  python3 -m benchmarks.primitives --backend warp --num-envs "${PRIM_ENVS:-4096}" \
    --trials "${PRIM_TRIALS:-1000}" --max-seconds "${PRIM_SECONDS:-200}" \
    --mode "${PRIM_MODE:-$pick_mode}" --graph-mode "${PRIM_GRAPH:-$pick_graph}" \
    $([ "$lanes" != auto ] && echo --lanes "$lanes") $([ "$rounds" = 1 ] && echo --rounds)
}
# The stream runner on the H100 (2026-12-14) did not finish 21,000 trials in 100 s, against ~1 s
# per 200-step lockstep batch. Time a short stream (PROBE_TRIALS per type, PROBE_LIMIT s each)
# under each CUDA-graph capture mode of PROBE_GRAPHS (suspect 1: Warp's default captures anew
# whenever the buffer addresses change; the staged modes capture once over staging buffers), then
# PROBE_EXTRA: "lanes" = refills reset all slots as one world-sized batch (suspect 2: a reset
# batch smaller than the world's nworld inside the loop), "rounds" = the same without the
# lax.cond (suspect 3), "lockstep" = one lockstep type for reference. The fastest stream probe
# (else lockstep) goes to /tmp/prim_choice, which the prim stage uses unless PRIM_* are set. The
# other stages keep VIMAJAX_GRAPH_MODE (their lockstep rollouts ran with the default capture).
stage_primprobe() {
  local since; since=$(wc -l < benchmarks/results.csv)
  local n=${PRIM_ENVS:-4096}
  probe() {
    timeout -k 5 "${PROBE_LIMIT:-75}" python3 -m benchmarks.primitives --backend warp \
      --num-envs "$n" --trials "${PROBE_TRIALS:-200}" --max-seconds 60 "$@"
  }
  for g in ${PROBE_GRAPHS:-warp_staged_ex jax none}; do probe --graph-mode "$g"; done
  for x in ${PROBE_EXTRA:-rounds lanes lockstep}; do
    case $x in
      lanes) probe --lanes "$n" ;;
      rounds) probe --lanes "$n" --rounds ;;
      lockstep) probe --trials 4096 --types block --mode lockstep ;;
    esac
  done
  python3 -m benchmarks.pick_graph_mode --since "$since" | tee /tmp/prim_choice
}
# The controller's attention alone: softmax vs the Pallas flash kernels under ATTN_CONFIGS
# (<block_q>x<block_k>x<num_warps>, benchmarks.attention's default list if unset), 200M shapes.
stage_attention() {
  python3 -m benchmarks.attention ${ATTN_CONFIGS:+--configs "$ATTN_CONFIGS"} --iters "${ATTN_ITERS:-20}"
}
stage_model() {
  python3 -m benchmarks.model --sizes "${MODEL_SIZES:-20M,92M,200M}" --batch 128 --max-seconds "${MODEL_SECONDS:-120}" \
    ${MODEL_DROPOUT:+--dropout "$MODEL_DROPOUT"} ${MODEL_PROFILE:+--profile "$MODEL_PROFILE"} \
    ${MODEL_ATTENTION:+--attention "$MODEL_ATTENTION"}
  # the kernel attribution (top non-GEMM kernels with their JAX source lines) comes back
  if [ -n "${MODEL_PROFILE:-}" ]; then
    for d in "$MODEL_PROFILE"/*/; do
      [ -f "$d/kernel_attribution.json" ] && cp "$d/kernel_attribution.json" "$ART/attribution_$(basename "$d").json"
    done
  fi
}
stage_train() {
  # 200M first (the target's size): init ~23 s + compile 68-81 s per size on an H100 (sessions 14, 17)
  python3 -m benchmarks.train --sizes "${TRAIN_SIZES:-200M,20M,2M}" --batch 128 --max-seconds "${TRAIN_SECONDS:-260}" \
    --pipeline-seconds "${TRAIN_PIPELINE_SECONDS:-40}" \
    ${TRAIN_DROPOUT:+--dropout "$TRAIN_DROPOUT"} ${TRAIN_ATTENTION:+--attention "$TRAIN_ATTENTION"}
}

# GEN_WRITE_PROCS=N: shards written by N worker processes from shared memory (vimajax.write_procs;
# session 25's 15 writer threads were serialised by the GIL); /dev/shm must hold the blocks
stage_gen() {
  [ -n "${GEN_WRITE_PROCS:-}" ] && df -h /dev/shm | tail -1
  python3 -m benchmarks.gen --num-envs "${GEN_ENVS:-512,4096,16384}" $(qopt "${GEN_QUEUE:-}") \
    --max-seconds "${GEN_SECONDS:-420}" ${GEN_ARGS:-} \
    ${GEN_WRITE_PROCS:+--write-procs "$GEN_WRITE_PROCS"} --json "$ART/gen${GEN_TAG:-}.json"
}
stage_oracles() {
  python3 -m benchmarks.oracles --seeds "${ORACLE_SEEDS:-1000}" --num-envs "${ORACLE_ENVS:-4096}" \
    --out "$ART/oracles.md" --json "$ART/oracles.json" ${ORACLE_TASKS:+--tasks "$ORACLE_TASKS"} \
    $(qopt "${ORACLE_QUEUE:-}") --dump-missed "$ART/oracle_missed.npz"
}
stage_eval() {
  python3 -m benchmarks.eval --part "${EVAL_PARTS:-oracle,agent}" --size 20M \
    --episodes-per-task "${EVAL_EPISODES:-200}" --num-envs "${EVAL_ENVS:-1024}" --out "$ART/eval" \
    $(qopt "${EVAL_QUEUE:-}") ${EVAL_AGENT_QUEUE:+--agent-queue "$EVAL_AGENT_QUEUE"} --json "$ART/eval.json"
}
# Lockstep batches against the episode queue, oracle rollout only (no rendering or writing). It
# writes the faster queue to /tmp/rq_choice ("1" first, so a run cut by its limit picks lockstep);
# gen, oracles and eval then use it unless GEN_QUEUE / ORACLE_QUEUE / EVAL_QUEUE are set.
stage_rollq() {
  echo 1 > /tmp/rq_choice
  python3 -m benchmarks.rollout_queue --num-envs "${RQ_ENVS:-4096}" --queue "${RQ_QUEUE:-4}" \
    ${RQ_TASKS:+--tasks "$RQ_TASKS"} --choice-file /tmp/rq_choice
}
# --queue for a stage: its variable if set, else rollq's pick if it ran, else nothing (the default).
qopt() {
  if [ -n "$1" ]; then echo "--queue $1"; elif [ -f /tmp/rq_choice ]; then echo "--queue $(cat /tmp/rq_choice)"; fi
}
export -f qopt

# Session 16 (fresh H100/H200): a stage spends ~100 s before its first compile (imports, World,
# first sampling and reset; prim prints it as "setup:"); gen's budget counts that and its 120-150 s
# compile, and its warm-up at 4096 x queue 4 is one call of 16,384 episodes, so 170 s ran past 250.
declare -A LIMIT=([env]=60 [world]=240 [worldjax]=150 [prim]=260 [primprobe]=320 [attention]=240 [model]=150 [train]=330 [gen]=480 [oracles]=300 [eval]=450 [rollq]=300)

pack() {
  cp benchmarks/results.csv "$OUT/results.csv" 2>/dev/null
  # files under 3 MiB only: one big file (an eval dir's frames) kept every later call's artifacts
  # over the 16 MiB a returned file may have (session 14); the big ones are listed instead
  (cd "$ART" && find . -type f -size +3M > "$OUT/artifacts_left_out.txt" \
    && find . -type f -size -3M -print0 | tar -czf "$OUT/artifacts.tar.gz" --null -T -) 2>/dev/null
}

# Warp compiles its kernels at their first launch (inside the first rollout), which took the
# task-13 oracles' first batch past 148 s on a fresh H200 and 21.9 s with the cache kept (session
# 22). The kernels are per sm arch and Warp version, so a cache from one sm_90 machine (H100 or
# H200) serves the next. Seeded from cache/warp_kernels.tar.gz where carried (fetched from $OUT,
# or built on a CPU by scripts/warp_aot.py), else from the tracked
# benchmarks/warp_kernels_sm90.tar.gz: the H100's own cache of session 25 (oracles, gen at 4096
# and 512 envs, eval; warp 1.18.0, mujoco-mjx 3.17.0), without its .cu sources and LTO files
# (1.4 MiB; with them 6.6 MiB would push the lean install's carry past 64 MiB). Each stage's end
# line counts the modules compiled and cached; the broadphase kernels are specialised per world
# count, so another num_envs compiles those (a few modules).
seed=cache/warp_kernels.tar.gz
[ -f "$seed" ] || seed=benchmarks/warp_kernels_sm90.tar.gz
if [ -f "$seed" ] && [ ! -d ~/.cache/warp ]; then
  mkdir -p ~/.cache/warp && tar -xzf "$seed" -C ~/.cache/warp \
    && echo "=== warp kernel cache seeded from $seed: $(du -sm ~/.cache/warp | cut -f1) MiB" | tee -a "$OUT/log.txt"
fi
save_warp_cache() {
  [ -d ~/.cache/warp ] && tar -czf "$OUT/warp_kernels.tar.gz" -C ~/.cache/warp . 2>/dev/null
}

for s in "$@"; do
  if ! declare -F "stage_$s" >/dev/null; then
    echo "unknown stage $s; valid: env world worldjax prim primprobe attention model train gen oracles eval rollq" | tee -a "$OUT/log.txt"; continue
  fi
  lim_var="LIMIT_$s"; lim=${!lim_var:-${LIMIT[$s]:-300}}
  echo "=== $s (limit ${lim}s) $(date -u +%T)" | tee -a "$OUT/log.txt"
  t0=$SECONDS; from=$(($(wc -l < "$OUT/log.txt") + 1))
  export -f "stage_$s"
  # Warp's "Module <name> <hash7> load on device 'cuda:0' took X ms  (compiled|cached)" lines stay
  # out of the log; they are counted into the stage's end line (did the carried cache hit?)
  : > /tmp/warp_module_loads.txt
  timeout -s ABRT -k 10 "$lim" bash -c "stage_$s" 2>&1 \
    | awk '/^ *Module .* took / {print >> "/tmp/warp_module_loads.txt"; next} {print; fflush()}' \
    | tee -a "$OUT/log.txt"
  rc=${PIPESTATUS[0]}
  # MJX-Warp prints each overflow once per world and step (its second line names the type): a
  # contact/constraint buffer overflow drops contacts, so count them per stage (ITERATIONS and
  # LS_ITERATIONS are the solver's iteration limits, not lost contacts)
  over=$(tail -n +"$from" "$OUT/log.txt" | grep -o 'OverflowType\.[A-Z_]*' | sort | uniq -c | tr -s ' \n' ' ')
  wm=$(awk '/\(compiled\)$/ {c++} /\(cached\)$/ {h++} /\(error\)$/ {e++}
    END {printf "%d compiled, %d cached%s", c, h, e ? ", " e " errors" : ""}' /tmp/warp_module_loads.txt)
  echo "=== $s done rc=$rc in $((SECONDS - t0)) s; MJX-Warp overflow prints: ${over:-none}; warp modules: $wm" | tee -a "$OUT/log.txt"
  # the first modules compiled anyway (name and hash: compare with the carried cache's folders)
  missed=$(awk '/\(compiled\)$/ {printf "%s %s, ", $2, $3}' /tmp/warp_module_loads.txt | cut -c1-600)
  [ -n "$missed" ] && echo "=== warp modules compiled in $s: ${missed%, }" | tee -a "$OUT/log.txt"
  # the caches a fresh machine rebuilds (could they be carried? Warp's kernels are per sm arch)
  echo "=== caches: warp $(du -sm ~/.cache/warp 2>/dev/null | cut -f1) MiB, jax $(du -sm /tmp/jax_cache 2>/dev/null | cut -f1) MiB" | tee -a "$OUT/log.txt"
  pack
  save_warp_cache
done
