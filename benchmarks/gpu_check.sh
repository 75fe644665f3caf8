#!/usr/bin/env bash
# The GPU check in one command, under 8 minutes on one GPU (H100 / H200 class), for a lent or
# new GPU machine; everything it prints also goes to one text file:
#
#     bash benchmarks/gpu_check.sh [OUT_DIR]        # default runs/benchmarks/gpu
#     GPU_CHECK_DRY_RUN=1 bash benchmarks/gpu_check.sh /tmp/gpu_dry   # CPU, tiny sizes, ~4 min
#
# Output: OUT_DIR/gpu_check.txt (all tables and logs), OUT_DIR/agent_speed_{fp32,bf16}.json,
# OUT_DIR/agent_speed_compiled.json,
# OUT_DIR/train_run/ (the short run's train.csv / eval.csv). Steps, with their time caps:
#
# 1. (~15 s) machine: GPU name, driver, memory (nvidia-smi), torch + CUDA versions, git commit.
# 2. (<= 2 x 100 s) benchmarks/agent_speed.py at 224 px, batch 256, eager, once with
#    precision fp32 and once bf16: sample / update / BC iteration / planning (4/6/8 iterations)
#    milliseconds; after each, peak GPU memory (torch.cuda.max_memory_allocated, and reserved)
#    and host peak RSS of that process.
# 3. (<= 150 s) the same with --compile (compile=true: the update's losses and the planner's
#    inner loop compiled, CUDA graphs where shapes are static), fp32 then bf16 in one process:
#    the same columns, plus the seconds of the first update and first planning call
#    (compilation included); a row not finished within the cap is not printed.
# 4. (what is left of the budget, <= 270 s) a short real run, cut by `timeout`:
#    modem train task=mw-assembly image_size=224 steps=5000 seed_steps=1000 device=cuda with
#    fewer BC / pretraining updates and small evaluations so that all phases start in time;
#    it is stopped with SIGTERM, prints its peak GPU memory and host RSS, and the script then
#    prints interaction steps/s per phase from its train.csv.
#
# GPU_CHECK_DRY_RUN=1 runs the same steps on the CPU at 32 px with tiny networks and a 75 s run,
# the compiled row in fp32 only (checks the script, not the GPU; about 4 minutes, most of it
# the CPU compiling). PYTHON=... picks the interpreter (default .venv/bin/python).
# The replay-memory and quick-preset train-loop benchmarks are CPU / disk measurements and are
# not part of this check (benchmarks/replay_memory.py, benchmarks/train_loop.py).
set -euo pipefail
cd "$(dirname "$0")/.."
OUT="${1:-runs/benchmarks/gpu}"
PY="${PYTHON:-.venv/bin/python}"
DRY="${GPU_CHECK_DRY_RUN:-0}"
BUDGET_S=470  # the whole script, seconds (8 minutes less a margin)
mkdir -p "$OUT"
LOG="$OUT/gpu_check.txt"
export MODEM_CACHE="${MODEM_CACHE:-$OUT/cache}"  # demos collected for the run stay in OUT_DIR

if [[ "$DRY" == 1 ]]; then
    DEVICE=cpu SIZE=32 BATCH=16 REPEATS=1 SPEED_CAP=100 RUN_CAP=75
    COMPILE_CAP=200 COMPILE_PRECISIONS=(fp32)
    RUN_ARGS=(task=mw-assembly image_size=32 steps=5000 seed_steps=100 pretrain_updates=5
              demos=1 bc_updates=5 batch_size=16 samples=16 elites=4 iterations=1 mlp_dim=32
              enc_dim=16 latent_dim=8 eval_every=100000 eval_episodes=1 eval_parallel=1
              checkpoint_every=100000 tensorboard=false device=cpu threads=1)
else
    DEVICE=cuda SIZE=224 BATCH=256 REPEATS=5 SPEED_CAP=100 RUN_CAP=270
    COMPILE_CAP=150 COMPILE_PRECISIONS=(fp32 bf16)
    RUN_ARGS=(task=mw-assembly image_size=224 steps=5000 seed_steps=1000 pretrain_updates=200
              bc_updates=200 eval_every=100000 eval_episodes=10 eval_parallel=10
              checkpoint_every=100000 tensorboard=false device=cuda)
fi

# Runs a Python script (argv after it) and then prints the peak GPU memory and host RSS of
# the process, also when it is stopped by SIGTERM (timeout); module "-m:modem.cli" = modem.
PEAKS_PY='
import runpy, signal, sys, torch
from pathlib import Path

def peaks(tag):
    if torch.cuda.is_available():
        alloc = torch.cuda.max_memory_allocated() / 1e9
        reserved = torch.cuda.max_memory_reserved() / 1e9
        gpu = f"peak GPU memory allocated {alloc:.2f} GB (reserved {reserved:.2f} GB)"
    else:
        gpu = "peak GPU memory: no CUDA device (dry run)"
    hwm = [l for l in Path("/proc/self/status").read_text().splitlines() if l.startswith("VmHWM")]
    rss = int(hwm[0].split()[1]) * 1024 / 1e9 if hwm else float("nan")
    print(f"[{tag}] {gpu}; host peak RSS {rss:.2f} GB", flush=True)

def stopped(signum, frame):
    peaks(TAG + ", stopped by timeout")
    sys.exit(124)

TAG, target, *argv = sys.argv[1:]
signal.signal(signal.SIGTERM, stopped)
if target.startswith("-m:"):
    from modem.cli import main
    code = main(argv)
else:
    sys.argv = [target, *argv]
    runpy.run_path(target, run_name="__main__")
    code = 0
peaks(TAG)
sys.exit(code)
'

# Interaction steps/s per phase from a run's train.csv (one row per training episode, with the
# cumulative steps/s since the run started: wall = step / steps_per_s).
STEPS_PY='
import csv, sys
from pathlib import Path
path = Path(sys.argv[1])
rows = list(csv.DictReader(path.open())) if path.exists() else []
rows = [r for r in rows if r.get("steps_per_s")]  # training episodes (not the BC row)
if not rows:
    sys.exit(f"no training episode logged in {path} (the run did not get past phase 1)")
print("| phase | episodes logged | last step | steps/s within the phase | steps/s since start |")
print("|---|---|---|---|---|")
for phase in dict.fromkeys(r["phase"] for r in rows):
    part = [r for r in rows if r["phase"] == phase]
    step = [int(r["step"]) for r in part]
    wall = [int(r["step"]) / float(r["steps_per_s"]) for r in part]
    within = (step[-1] - step[0]) / (wall[-1] - wall[0]) if len(part) > 1 else float("nan")
    total = float(part[-1]["steps_per_s"])
    print(f"| {phase} | {len(part)} | {step[-1]} | {within:.2f} | {total:.2f} |")
print("(within: between the first and the last episode the phase logged, so phase 1 and the")
print(" seeding before the first logged episode are not counted in it)")
'

check() {
    local commit
    commit="$(git rev-parse --short HEAD 2>/dev/null || echo 'not a git checkout')"
    git diff --quiet HEAD -- src benchmarks 2>/dev/null || commit+=" + uncommitted changes"
    echo "== gpu_check $(date -u +%FT%TZ) on $(hostname), commit $commit, dry run=$DRY"
    if command -v nvidia-smi >/dev/null; then
        nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader
    fi
    "$PY" - "$DEVICE" <<'EOF'
import os, sys, torch
print(f"torch {torch.__version__}, CUDA {torch.version.cuda}, {os.cpu_count()} CPUs")
if sys.argv[1] == "cuda":
    assert torch.cuda.is_available(), "no CUDA device visible to torch"
    print(torch.cuda.get_device_name(0))
EOF

    for precision in fp32 bf16; do
        echo
        echo "== agent_speed $SIZE px, $precision, eager (cap ${SPEED_CAP} s)"
        timeout -k 10 "$SPEED_CAP" "$PY" -c "$PEAKS_PY" "agent_speed $precision" \
            benchmarks/agent_speed.py --device "$DEVICE" --sizes "$SIZE" --batch "$BATCH" \
            --repeats "$REPEATS" --precision "$precision" --out "$OUT/agent_speed_$precision.json" \
            || echo "agent_speed $precision failed or ran past ${SPEED_CAP} s (exit $?)"
    done
    echo
    echo "== agent_speed $SIZE px, ${COMPILE_PRECISIONS[*]}, compiled (cap ${COMPILE_CAP} s)"
    timeout -k 10 "$COMPILE_CAP" "$PY" -c "$PEAKS_PY" "agent_speed compiled" \
        benchmarks/agent_speed.py --device "$DEVICE" --sizes "$SIZE" --batch "$BATCH" \
        --repeats "$REPEATS" --precision "${COMPILE_PRECISIONS[@]}" --compile \
        --out "$OUT/agent_speed_compiled.json" \
        || echo "agent_speed compiled failed or ran past ${COMPILE_CAP} s (exit $?)"

    local left=$((BUDGET_S - SECONDS - 15)) cap="$RUN_CAP"
    ((left < cap)) && cap="$left"
    echo
    echo "== short real run (cut at ${cap} s): modem train ${RUN_ARGS[*]}"
    rm -rf "$OUT/train_run"
    if ((cap < 30)); then
        echo "skipped: only ${cap} s of the ${BUDGET_S} s budget left"
    else
        local rc=0
        timeout -k 15 "$cap" "$PY" -c "$PEAKS_PY" "modem train" -m:modem.cli train \
            "${RUN_ARGS[@]}" run_dir="$OUT/train_run" || rc=$?
        echo "modem train exit $rc (124 = stopped by the time cap, as planned)"
        "$PY" -c "$STEPS_PY" "$OUT/train_run/train.csv" || true
    fi
    echo
    echo "== done in ${SECONDS} s; tables: $LOG"
}

check 2>&1 | tee "$LOG"
