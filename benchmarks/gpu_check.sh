#!/usr/bin/env bash
# The GPU check in one command for a lent or new GPU machine (H100 / H200 class): about 10
# minutes, at most 13 by its parts' caps; everything it prints also goes to one text file:
#
#     bash benchmarks/gpu_check.sh [OUT_DIR]        # default runs/benchmarks/gpu
#     GPU_CHECK_DRY_RUN=1 bash benchmarks/gpu_check.sh /tmp/gpu_dry   # CPU, tiny sizes
#     GPU_CHECK_PARTS="machine run" bash benchmarks/gpu_check.sh     # some parts only
#
# Each part runs in its own process under its own time cap (`timeout`), and what it measured
# is written when it ends, so a part that fails or runs past its cap costs only itself:
# OUT_DIR/gpu_check.txt (all tables and logs), OUT_DIR/parts.tsv (one line per part: its
# status and seconds), OUT_DIR/<part>.json, OUT_DIR/train_run/ (train.csv, eval.csv). Parts in
# order (the most wanted first), with their caps:
#
# machine (30 s): GPU, driver, memory (nvidia-smi), torch + CUDA versions, git commit, and
#   whether torch.compile's inductor finds a C compiler and the Python headers.
# speed_fp32, speed_bf16 (75 s each): benchmarks/agent_speed.py at 224 px, batch 256, eager:
#   sample (from the replay's copy in GPU memory, and from the host arrays through
#   page-locked memory) / update / BC iteration / planning (4/6/8 iterations) milliseconds;
#   peak GPU memory (allocated, reserved) and host peak RSS of the process.
# render_gpu, render_cpu (45 s each): benchmarks/render_fps.py, mw-assembly 224 px, frames/s
#   with the GPU's own EGL (the NVIDIA driver's EGL vendor library, MUJOCO_GL=egl) and with
#   Mesa's llvmpipe (the CPU's), each naming the GL renderer that drew.
# run (270 s): a short real run sized to reach phase 3 well inside its cap: modem train
#   task=mw-assembly image_size=224, 5 demos, 200 BC and 200 pretraining updates, 500 seeding
#   steps, 500 phase-3 steps at the full planning horizon (MUJOCO_GL=egl), replay_device=auto;
#   its peak GPU memory and host RSS, then interaction steps/s per phase from its train.csv.
# compiled_fp32, compiled_bf16 (120 s each): agent_speed.py with --compile (the update's losses
#   and the planner's inner loop compiled, CUDA graphs where shapes are static), one precision
#   per process: the same columns plus the seconds of the first update and planning call.
#
# GPU_CHECK_DRY_RUN=1 runs every part on the CPU at 32 px with tiny networks (the render_gpu
# part with the default EGL: it checks the script, not the GPU; about 10 minutes on 2 busy
# cores, most of it compiling). PYTHON=... picks the interpreter (default .venv/bin/python).
set -euo pipefail
cd "$(dirname "$0")/.."
OUT="${1:-runs/benchmarks/gpu}"
PY="${PYTHON:-.venv/bin/python}"
DRY="${GPU_CHECK_DRY_RUN:-0}"
ALL_PARTS="machine speed_fp32 speed_bf16 render_gpu render_cpu run compiled_fp32 compiled_bf16"
PARTS=" ${GPU_CHECK_PARTS:-$ALL_PARTS} "
mkdir -p "$OUT"
LOG="$OUT/gpu_check.txt"
SUMMARY="$OUT/parts.tsv"
export MODEM_CACHE="${MODEM_CACHE:-$OUT/cache}"  # demos collected for the run stay in OUT_DIR

if [[ "$DRY" == 1 ]]; then
    DEVICE=cpu SIZE=32 BATCH=16 REPEATS=1 FRAMES=5 THREADS=(--threads 1)
    SPEED_CAP=150 RENDER_CAP=60 RUN_CAP=240 COMPILE_CAP=420
    RUN_ARGS=(task=mw-assembly image_size=32 steps=300 seed_steps=100 pretrain_updates=5
              demos=1 bc_updates=5 batch_size=16 samples=16 elites=4 iterations=1 mlp_dim=32
              enc_dim=16 latent_dim=8 horizon_warmup=1 eval_every=100000 eval_episodes=1
              eval_parallel=1 checkpoint_every=100000 tensorboard=false device=cpu threads=1)
else
    DEVICE=cuda SIZE=224 BATCH=256 REPEATS=5 FRAMES=50 THREADS=()
    SPEED_CAP=75 RENDER_CAP=45 RUN_CAP=270 COMPILE_CAP=120
    RUN_ARGS=(task=mw-assembly image_size=224 steps=1000 seed_steps=500 demos=5
              pretrain_updates=200 bc_updates=200 horizon_warmup=1 eval_every=100000
              eval_episodes=2 eval_parallel=2 checkpoint_every=100000 tensorboard=false
              device=cuda replay_device=auto)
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
if "interact" not in {r["phase"] for r in rows}:
    sys.exit("the run did not reach phase 3 within its cap")
'

MACHINE_PY='
import os, sys, sysconfig, torch
print(f"torch {torch.__version__}, CUDA {torch.version.cuda}, {os.cpu_count()} CPUs")
headers = os.path.join(sysconfig.get_paths()["include"], "Python.h")
found = headers if os.path.exists(headers) else "missing"
print(f"Python headers (inductor): {found}")
if sys.argv[1] == "cuda":
    assert torch.cuda.is_available(), "no CUDA device visible to torch"
    free, total = torch.cuda.mem_get_info()
    print(f"{torch.cuda.get_device_name(0)}: {free / 2**30:.1f} of {total / 2**30:.1f} GiB free")
'

part() {  # part NAME CAP COMMAND...: one part in its own process under its cap, if selected
    local name=$1 cap=$2 start=$SECONDS rc=0 status=ok
    shift 2
    echo
    echo "== $name (cap ${cap} s)"
    if [[ -n "${PART_NOTE:-}" ]]; then echo "$PART_NOTE"; fi
    timeout -k 10 "$cap" "$@" || rc=$?
    if ((rc == 124 || rc == 137)); then
        status="cut at its ${cap} s cap"
    elif ((rc != 0)); then
        status="failed (exit $rc)"
    fi
    printf '%s\t%s\t%d s\n' "$name" "$status" $((SECONDS - start)) >>"$SUMMARY"
    echo "-- $name: $status, $((SECONDS - start)) s"
}

wanted() { [[ "$PARTS" == *" $1 "* ]]; }

egl_vendor() {  # the EGL vendor library file of the NVIDIA driver or of Mesa ($1), if any
    ls /usr/share/glvnd/egl_vendor.d/*"$1"*.json /etc/glvnd/egl_vendor.d/*"$1"*.json \
        2>/dev/null | head -1 || true
}

speed() {  # speed PART CAP PRECISION [--compile]
    part "$1" "$2" "$PY" -c "$PEAKS_PY" "agent_speed $3${4:+ compiled}" \
        benchmarks/agent_speed.py --device "$DEVICE" --sizes "$SIZE" --batch "$BATCH" \
        --repeats "$REPEATS" --precision "$3" --replay-device device "${THREADS[@]}" ${4:-} \
        --out "$OUT/$1.json"
}

render() {  # render PART: frames/s with the GPU's EGL (render_gpu) or Mesa's (render_cpu)
    local vendor
    vendor="$(egl_vendor "$([[ $1 == render_gpu ]] && echo nvidia || echo mesa)")"
    if [[ -z "$vendor" && $1 == render_gpu && "$DRY" != 1 ]]; then
        echo
        echo "== render_gpu: no NVIDIA EGL vendor library (glvnd egl_vendor.d): skipped"
        printf 'render_gpu\tskipped (no NVIDIA EGL)\t0 s\n' >>"$SUMMARY"
        return
    fi
    [[ "$DRY" == 1 && $1 == render_gpu ]] && vendor=""  # dry run: the default EGL
    part "$1" "$RENDER_CAP" env MUJOCO_GL=egl PYOPENGL_PLATFORM=egl \
        ${vendor:+__EGL_VENDOR_LIBRARY_FILENAMES="$vendor"} "$PY" benchmarks/render_fps.py \
        --size "$SIZE" --frames "$FRAMES" --label "$1" --out "$OUT/$1.json"
}

check() {
    local commit
    commit="$(git rev-parse --short HEAD 2>/dev/null || echo 'not a git checkout')"
    git diff --quiet HEAD -- src benchmarks 2>/dev/null || commit+=" + uncommitted changes"
    echo "== gpu_check $(date -u +%FT%TZ) on $(hostname), commit $commit, dry run=$DRY"
    echo "parts: $PARTS"
    : >"$SUMMARY"
    if wanted machine; then
        command -v nvidia-smi >/dev/null &&
            nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader
        echo "C compiler (inductor): $(cc --version 2>/dev/null | head -1 || echo missing)"
        part machine 30 "$PY" -c "$MACHINE_PY" "$DEVICE"
    fi
    wanted speed_fp32 && speed speed_fp32 "$SPEED_CAP" fp32
    wanted speed_bf16 && speed speed_bf16 "$SPEED_CAP" bf16
    wanted render_gpu && render render_gpu
    wanted render_cpu && render render_cpu
    if wanted run; then
        rm -rf "$OUT/train_run"
        PART_NOTE="modem train ${RUN_ARGS[*]}" part run "$RUN_CAP" env MUJOCO_GL=egl "$PY" -c "$PEAKS_PY" "modem train" \
            -m:modem.cli train "${RUN_ARGS[@]}" run_dir="$OUT/train_run"
        if ! "$PY" -c "$STEPS_PY" "$OUT/train_run/train.csv"; then
            printf 'run_phase_3\tfailed (no phase-3 steps/s)\t0 s\n' >>"$SUMMARY"
        fi
    fi
    wanted compiled_fp32 && speed compiled_fp32 "$COMPILE_CAP" fp32 --compile
    wanted compiled_bf16 && speed compiled_bf16 "$COMPILE_CAP" bf16 --compile
    echo
    echo "== done in ${SECONDS} s; parts:"
    cat "$SUMMARY"
    echo "tables: $LOG"
    ! grep -qE $'\t(failed|cut)' "$SUMMARY"  # exit 1 when a part failed or was cut
}

check 2>&1 | tee "$LOG"
exit "${PIPESTATUS[0]}"
