#!/usr/bin/env bash
# Every GPU benchmark of bench/, sized to fit one 10-minute device command; tables go to $OUT.
# On the device machine, with this project and its dependencies installed (no network there: pip install from wheels):
#   bash bench/run_all.sh            # collect, train, eval, a kernel profile of training: ~7 min on an H100
#   bash bench/run_all.sh ledger     # the results ledger's rows 1-3 (bench/protocol.py ROWS) in order, as many jobs (2-4 seeds
#                                    # of one agent) as fit; one summary per job in $OUT/ledger/ as it ends. Jobs whose
#                                    # summaries are under results/ are skipped: copy each call's summaries there, commit,
#                                    # call again. LEDGER_ROWS, LEDGER_SEEDS (8; 4: seeds 0-3 of each row first),
#                                    # LEDGER_SEEDS_PER_JOB, LEDGER_BUDGET (s); MJX_GCRL_COMMIT=<hash>
#                                    # names the commit in the summaries where the tree travels without .git
#   bash bench/run_all.sh protocol   # protocol 100k on one comparison: PROTOCOL_ENV, PROTOCOL_AGENTS, PROTOCOL_SEEDS,
#                                    # PROTOCOL_SEEDS_PER_JOB, PROTOCOL_DTYPE (the same jobs and files as ledger)
#   bash bench/run_all.sh eval       # evaluation split into its parts (seed vmap, policy, physics): ~5 min
#   bash bench/run_all.sh scale      # collection at scale: 10M point transitions in chunks to disk vs the 1M single call, 10M ant (~9.5 min)
#   bash bench/run_all.sh ant        # ant parity (float32 matmuls), 1M ant collection, expert + oracle success
#   bash bench/run_all.sh humanoid   # humanoid maze env steps/s (1024, 8192 worlds; medium, giant) beside the C engine on
#                                    # one core, then MJX parity with the C engine (default and 100/50 solvers) (~8 min)
#   bash bench/run_all.sh humanoid-expert  # the humanoid expert's PPO for HX_BUDGET s (540), resumed from bench/carry/humanoid_expert
#                                    # (HX_INIT), into $OUT/humanoid_expert/; HX_MAZE=medium: the maze fine-tune, from
#                                    # bench/carry/humanoid_maze into $OUT/humanoid_maze/; HX_ARGS: more flags
#   bash bench/run_all.sh humanoid-check   # the 1M humanoidmaze-medium-navigate collection beside ogbench's loop,
#                                    # then the shipped expert's oracle-steered success (HX_LAYOUTS, default giant) (~7 min)
#   bash bench/run_all.sh fused      # bar 2: the frozen passes as fused kernels, alone and in the update, then a profile (~8 min)
#   bash bench/run_all.sh train      # bar 2: TRAIN_CONFIGS beside the host loop, then a kernel profile (PROFILE_OPTIONS, e.g. foldout; default: the default program) (~4 min)
#   bash bench/run_all.sh precision  # bfloat16's float32 ends: error at trained scale and updates/s, beside OLD's program (~7 min)
#   bash bench/run_all.sh reference  # learning parity beside the reference implementations in REF (~8 min; REF_AGENTS, REF_SEEDS, REF_STEPS)
#   bash bench/run_all.sh ant-train  # HIQL beside Pi-HIQL on antmaze-large-navigate (ENV=... for another maze, e.g.
#                                    # pointmaze-medium-navigate; DTYPE, BUDGET), 4 seeds, equal updates in a time budget;
#                                    # the collection beside ogbench's loop; ledger summaries in $OUT/ledger/
#   bash bench/run_all.sh zoo        # every agent: seed-updates/s of 8 seeds (ZOO_CONFIGS) beside HIQL's on GPU 0, while
#                                    # the others train each agent 50k updates x 4 seeds on pointmaze-medium-navigate and
#                                    # evaluate it, published 1M figures beside (~9 min on 8 GPUs; ZOO_AGENTS, ZOO_STEPS)
set -u
export XLA_PYTHON_CLIENT_PREALLOCATE=false
case "${1:-}" in
  ""|ant|ant-train|eval|fused|humanoid|humanoid-check|humanoid-expert|ledger|precision|protocol|reference|scale|train|zoo) ;;
  *) echo "bench/run_all.sh: unknown mode '$1'; the modes are in this script's header" >&2; exit 2;;
esac
OUT=${OUT:-bench/out}; mkdir -p "$OUT"; export OUT
# every dependency of pyproject.toml installed, or a message naming those that are not (the device has no network:
# build their wheels on a machine that has, and install them there)
python3 - "$(dirname "$0")/../pyproject.toml" <<'PY' || exit 1
import importlib.metadata as md, re, sys, tomllib
deps = tomllib.load(open(sys.argv[1], 'rb'))['project']['dependencies']
missing = []
for dep in deps:
    try:
        md.version(re.split(r'[<>=!~\[; ]', dep)[0])
    except md.PackageNotFoundError:
        missing.append(dep)
if missing:
    sys.exit('bench/run_all.sh: not installed: ' + ', '.join(missing) + " (pyproject.toml's dependencies)")
PY
# compiled programs kept on disk (/tmp stays on a warm device machine between calls): a later call's same programs
# load instead of compiling (a 2-seed Pi-HIQL job's compiles, 95 s -> 34 s on an H100). The compile seconds in the
# benchmarks' tables then read low: JAX_COMPILATION_CACHE_DIR= (empty) turns the cache off
export JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR-/tmp/mjx_gcrl_xla_cache}
# ...and carried to a fresh machine (bench/xla_cache.py; one path on every machine, which an entry's key names): the
# tars of a carried .xla_cache/ unpack into it, and XLA_CACHE_BACK=1 packs its newest entries (15 MiB at most) into
# $OUT/xla_cache.tar as the script ends, to keep in .xla_cache/ here (one of the 8 files that come back)
if [ -n "$JAX_COMPILATION_CACHE_DIR" ]; then
  [ -d .xla_cache ] && python3 "$(dirname "$0")/xla_cache.py" unpack .xla_cache "$JAX_COMPILATION_CACHE_DIR"
  [ "${XLA_CACHE_BACK:-0}" = 1 ] && \
    trap 'python3 "$(dirname "$0")/xla_cache.py" pack "$JAX_COMPILATION_CACHE_DIR" "$OUT/xla_cache.tar"' EXIT
fi
# the device tool brings back 8 files at most: `fold` moves each step's tables into tables.md as it ends
fold() { for f in "$OUT"/*.md; do case "$f" in "$OUT/tables.md"|"$OUT/reference.md") ;;
           *) { cat "$f"; echo; rm "$f"; } >> "$OUT/tables.md";; esac; done
         find "$OUT" -maxdepth 1 -name '*.json' ! -name reference.json -delete; }
run() { local t=$1; shift; echo "+ $*"; timeout "$t" python3 -u "$@" 2>&1 | grep -v -i 'warp' | tee -a "$OUT/bench.log" | tail -12; }
if [ "${1:-}" = precision ]; then
  # bfloat16 with float32 ends against the program before them (OLD: a directory holding that
  # program's mjx_gcrl/ and bench/): 8 bf16 Pi-HIQL seeds' updates/s, old then new (NEW_CONFIGS,
  # e.g. XLA's frozen passes and the LayerNorm folds beside the default; OLD_AGAIN=1: old again,
  # the spread), then the frozen passes' error at trained scale, new then old (~6 min)
  # OLD's own bench/bench_precision.py when it has one (a tree from before the package layout), else this one
  old=$(cd "${OLD:-.old}" && pwd); site=${SITE:-$PWD/.site}
  [ -f "$old/bench/bench_precision.py" ] || cp bench/bench_precision.py "$old/bench/"
  nvidia-smi --query-gpu=name --format=csv,noheader
  timeout 90 python3 collect.py --dataset pointmaze-medium-navigate --num-episodes 200 --out-dir /tmp/ds >/dev/null 2>&1
  for tree in "$old" "$PWD" ${OLD_AGAIN:+"$old"}; do
    tag=$([ "$tree" = "$PWD" ] && echo new || echo old)
    configs=$([ "$tree" = "$PWD" ] && echo "${NEW_CONFIGS:-bfloat16:8}" || echo bfloat16:8)
    (cd "$tree" && PYTHONPATH="$site:$tree" run "${TRAIN_TIMEOUT:-260}" bench/bench_train.py --agents pi-hiql \
        --chunk "${CHUNK:-500}" --host-updates 0 --configs $configs --dataset-dir /tmp/ds --label "$tag program" \
        --out-name "train_$tag.md"); fold
  done
  for tree in "$PWD" "$old"; do
    tag=$([ "$tree" = "$PWD" ] && echo new || echo old)
    (cd "$tree" && PYTHONPATH="$site:$tree" run 150 bench/bench_precision.py --label "$tag program" \
        --out-name "precision_$tag.md"); fold
  done
  exit
fi
if [ "${1:-}" = reference ]; then
  # learning parity: this project's agents beside the reference implementations (REF: a directory
  # holding ogbench_impls/ and eik_hiql/ checkouts) on one 1M-transition dataset, one process per agent
  ref=$(cd "${REF:-.ref}" && pwd)
  python3 collect.py --dataset pointmaze-medium-navigate --out-dir /tmp/ds 2>&1 | grep -v -i warp | tail -2
  for agent in ${REF_AGENTS:-pi-hiql hiql gcivl}; do
    timeout "${REF_TIMEOUT:-540}" python3 bench/bench_reference.py --agents "$agent" --seeds "${REF_SEEDS:-8}" --steps "${REF_STEPS:-10000}" \
        --episodes 10 --hidden 256 256 --batch 256 --dataset-dir /tmp/ds --jobs "${REF_JOBS:-4}" \
        --ogbench-impls "$ref/ogbench_impls" --eik-hiql "$ref/eik_hiql" --out "$OUT/reference_$agent.json" \
        > "$OUT/reference_$agent.log" 2>&1 &
  done
  wait
  # three files back: the tables, every result, the logs' ends
  grep -h -A6 "^## " "$OUT"/reference_*.log > "$OUT/reference.md"
  python3 -c "import json, glob; json.dump({f: json.load(open(f)) for f in sorted(glob.glob('$OUT/reference_*.json'))}, open('$OUT/reference.json', 'w'), indent=1)"
  for f in "$OUT"/reference_*.log; do echo "== $f"; grep -v -i warp "$f" | tail -25; done > "$OUT/reference.log"
  rm -f "$OUT"/bench_reference.* "$OUT"/reference_*
  [ "${2:-}" = then-precision ] && exec bash "$0" precision
  exit
fi
if [ "${1:-}" = ledger ]; then
  # estimates (bench/protocol.py ESTIMATE) gate each job, so none is cut off at the call's limit
  run 590 bench/protocol.py --rows ${LEDGER_ROWS:-1 2 3} --seeds "${LEDGER_SEEDS:-8}" --seeds-per-job "${LEDGER_SEEDS_PER_JOB:-auto}" \
      --time-budget-s "${LEDGER_BUDGET:-540}" --done results --dataset-dir /tmp/ds --value-maps
  exit
fi
if [ "${1:-}" = protocol ]; then
  run 590 bench/protocol.py --env "${PROTOCOL_ENV:-pointmaze-medium-navigate}" --agents ${PROTOCOL_AGENTS:-hiql pi-hiql} \
      --seeds "${PROTOCOL_SEEDS:-8}" --seeds-per-job "${PROTOCOL_SEEDS_PER_JOB:-auto}" --dtype "${PROTOCOL_DTYPE:-float32}" \
      --time-budget-s "${LEDGER_BUDGET:-540}" --done results --dataset-dir /tmp/ds --value-maps
  exit
fi
nvidia-smi --query-gpu=name --format=csv,noheader
if [ "${1:-}" = zoo ]; then
  timeout 120 python3 collect.py --dataset pointmaze-medium-navigate --out-dir /tmp/ds 2>&1 | grep -v -i warp | tail -2
  n=$(nvidia-smi -L | grep -c '^GPU ')
  agents=${ZOO_AGENTS:-all}
  CUDA_VISIBLE_DEVICES=0 run 540 bench/bench_train.py --agents ${ZOO_TRAIN_AGENTS:-hiql gcbc gciql pi-gciql crl qrl pi-qrl pi-hiqrl} \
      --chunk 500 --host-updates 0 --configs ${ZOO_CONFIGS:-bfloat16:8} --dataset-dir /tmp/ds --out-name zoo_train.md &
  # the learning check needs the other GPUs: on a one-GPU machine only the seed-updates/s table runs
  [ "$n" -gt 1 ] && run 570 bench/learning_check.py --agents $agents --seeds 4 --train-steps "${ZOO_STEPS:-50000}" \
      --dataset-dir /tmp/ds --gpus $(seq -s ' ' 1 $((n - 1))) --agent-timeout-s 560 &
  wait; fold
  exit
fi
if [ "${1:-}" = ant ]; then
  run 90 bench/bench_ant.py --layouts medium --batch 1024 --walls local --ogbench-steps 1000 --steps 20 --diagnose
  run 150 bench/bench_collect.py --dataset antmaze-large-navigate --walls local --ogbench-steps 1000 --repeats 1
  run 200 bench/bench_oracle.py --layouts large giant --episodes 50
  exit
fi
if [ "${1:-}" = humanoid ]; then
  # one compile per layout x worlds (the reset: one per layout), then one per solver in the parity
  run 330 bench/bench_humanoid.py --throughput --worlds 1024 8192 --layouts medium giant --steps 100
  run 220 bench/bench_humanoid.py --solvers default 100/50 --steps 20 --envs 64
  fold
  exit
fi
if [ "${1:-}" = humanoid-expert ]; then
  # the humanoid expert's PPO (python -m mjx_gcrl.expert.humanoid), resumed from HX_INIT (default
  # bench/carry/humanoid_expert, where the chain's latest state is committed) when that holds a run.
  # $OUT/humanoid_expert/ comes back with humanoid_expert.npz, ppo_state.msgpack and progress.csv: copy
  # them there and commit them for the next call; a link's policy ships when its humanoid_expert.npz is
  # copied to mjx_gcrl/assets/
  # HX_MAZE=<layout>: the maze fine-tune instead, its own chain (bench/carry/humanoid_maze, into
  # $OUT/humanoid_maze/), started from the open-floor chain's state when it holds no run yet
  name=humanoid_expert; maze=()
  [ -n "${HX_MAZE:-}" ] && name=humanoid_maze && maze=(--maze "$HX_MAZE" --init bench/carry/humanoid_expert)
  src=${HX_INIT:-bench/carry/$name}
  mkdir -p "$OUT/$name"
  [ -f "$src/ppo_state.msgpack" ] && cp "$src"/ppo_state.msgpack "$src"/humanoid_expert.npz "$src"/progress.csv "$OUT/$name/"
  # the compile cache's entries before and after: programs compiled (a miss writes one) rather than loaded
  entries() { ls "${JAX_COMPILATION_CACHE_DIR:-/nonexistent}" 2>/dev/null | grep -c -- '-cache$'; }
  before=$(entries)
  run 590 -m mjx_gcrl.expert.humanoid --out "$OUT/$name" --time-budget-s "${HX_BUDGET:-540}" ${maze[@]+"${maze[@]}"} ${HX_ARGS:-}
  echo "xla_cache: $before entries before the run, $(( $(entries) - before )) written by it (compiled, not loaded)" | tee -a "$OUT/bench.log"
  exit
fi
if [ "${1:-}" = humanoid-check ]; then
  # the humanoid expert of MJX_GCRL_HUMANOID_EXPERT (default the shipped mjx_gcrl/assets/humanoid_expert.npz):
  # the 1M-transition humanoidmaze-medium-navigate collection beside the ogbench loop (needs the wheels of
  # ogbench, gymnasium, farama-notifications, cloudpickle, imageio and glfw; on a fresh H200 the collection
  # compiled in 156 s and the script took 250 s), then the expert's oracle-steered success on the 5 tasks of
  # HX_LAYOUTS (HX_EPISODES per task; giant's 100 worlds of 4000 steps took 131 s with compiling on an H100,
  # so one layout fits this call). Its speed and falls over 1024 envs are bench/bench_expert.py's own call
  # (five policies: 300 s and more on an H200)
  run 300 bench/bench_collect.py --dataset humanoidmaze-medium-navigate --walls local --ogbench-steps 2000 --repeats 1
  run 200 bench/bench_oracle.py --body humanoid --layouts ${HX_LAYOUTS:-giant} --episodes "${HX_EPISODES:-20}"
  fold
  exit
fi
if [ "${1:-}" = scale ]; then
  # collection at scale: the 1M single call, 10x pointmaze-medium-navigate in chunks to disk,
  # antmaze-large-navigate at 10M in what is left of the budget (each phase its own process)
  run 590 bench/bench_collect.py --scale --budget-s 550
  exit
fi
if [ "${1:-}" = fused ]; then
  # the value net's frozen passes as fused kernels: alone (FUSED_TILES: tile sizes beside
  # XLA's program), then in the update beside XLA's frozen passes and the host loop, then a profile
  run 150 bench/bench_fused.py --seeds 8 --batch 1024 ${FUSED_TILES:+--tiles $FUSED_TILES}
  timeout 90 python3 collect.py --dataset pointmaze-medium-navigate --num-episodes 200 --out-dir /tmp/ds >/dev/null 2>&1
  run 200 bench/bench_train.py --agents pi-hiql --chunk 500 --host-updates 300 \
      --configs ${TRAIN_CONFIGS:-bfloat16:8:xla bfloat16:8:pallas} --dataset-dir /tmp/ds
  [ "${PROFILE:-1}" = 0 ] || run 110 bench/profile_train.py --agent pi-hiql --seeds 8 --dtype bfloat16 --chunk 100 \
      --options pallas --top 400
  rm -f "$OUT"/*.json
  exit
fi
if [ "${1:-}" = train ]; then
  timeout 90 python3 collect.py --dataset pointmaze-medium-navigate --num-episodes 200 --out-dir /tmp/ds >/dev/null 2>&1
  run 300 bench/bench_train.py --agents pi-hiql --chunk 500 --host-updates 300 \
      --configs ${TRAIN_CONFIGS:-bfloat16:8:unfold bfloat16:8 bfloat16:8:foldout} --dataset-dir /tmp/ds
  run 120 bench/profile_train.py --agent pi-hiql --seeds 8 --dtype bfloat16 --chunk 100 --options "${PROFILE_OPTIONS:-}"
  rm -f "$OUT"/*.json
  exit
fi
if [ "${1:-}" = eval ]; then
  run 420 bench/bench_eval.py --seeds 1 --variants trainer agent zero
  exit
fi
if [ "${1:-}" = ant-train ]; then
  # collection ~70 s, the two training compiles in parallel ~30 s, one joint evaluation (its
  # compile hidden behind training) ~60 s: the rest of the call trains. The collection is tabled
  # beside OGB_STEPS steps of ogbench's CPU loop, and each agent's ledger summary (protocol
  # custom) goes to $OUT/ledger/, to commit under results/custom/
  run 570 bench/antmaze_train.py --env "${ENV:-antmaze-large-navigate}" --seeds 4 --time-budget-s "${BUDGET:-300}" \
      --dtype "${DTYPE:-float32}" --ogbench-steps "${OGB_STEPS:-2000}" --ledger
  exit
fi
run 120 bench/bench_collect.py --walls local --repeats 1 --ogbench-steps 5000
run 240 bench/bench_train.py --agents pi-hiql --chunk 500 --host-updates 200 --configs float32:1 float32:8 bfloat16:8
run 100 bench/bench_eval.py --seeds 1
run 90 bench/profile_train.py --agent pi-hiql --seeds 8 --dtype bfloat16 --chunk 100
