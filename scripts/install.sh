#!/usr/bin/env bash
# Install modem into ./.venv: system packages for headless rendering, PyTorch (a CPU build
# unless an NVIDIA GPU is present), the project with every benchmark suite and the demo readers
# (the `all` extra: Minari, and pyarrow + av for LeRobot datasets), and with --test the test
# tools. Safe to run again. Settings (environment variables):
#   PYTHON=python3.11        interpreter for the virtual environment
#   VENV=.venv               where the virtual environment goes
#   MODEM_SKIP_APT=1         do not install Debian packages
#   MODEM_TORCH=cpu|cuda     force the PyTorch build (default: cuda if nvidia-smi sees a GPU)
#   MODEM_TORCH_INDEX=URL    extra package index for PyTorch (default for cpu: PyTorch's CPU index)
set -euo pipefail
cd "$(dirname "$0")/.."

extras="all"
[[ "${1:-}" == "--test" ]] && extras="all,test"
VENV="${VENV:-.venv}"
TORCH_VERSION="2.13.0"
RENDER_PACKAGES=(libegl1 libegl-mesa0 libgl1-mesa-dri libosmesa6)

say() { printf '\n==> %s\n' "$*"; }

if [[ -z "${MODEM_SKIP_APT:-}" ]] && command -v apt-get >/dev/null; then
    missing=()
    for p in "${RENDER_PACKAGES[@]}"; do
        dpkg -s "$p" >/dev/null 2>&1 || missing+=("$p")
    done
    if (( ${#missing[@]} )); then
        say "installing Debian packages for headless rendering: ${missing[*]}"
        sudo_cmd=""
        [[ $(id -u) -ne 0 ]] && sudo_cmd="sudo"
        $sudo_cmd apt-get update -qq
        DEBIAN_FRONTEND=noninteractive $sudo_cmd apt-get install -y -qq --no-install-recommends "${missing[@]}"
    fi
fi

PYTHON="${PYTHON:-$(command -v python3.11 || command -v python3)}"
if ! "$PYTHON" -c 'import sys; sys.exit(sys.version_info[:2] != (3, 11))'; then
    echo "modem needs Python 3.11; $PYTHON is $("$PYTHON" --version 2>&1). Set PYTHON=/path/to/python3.11." >&2
    exit 1
fi
if [[ ! -x "$VENV/bin/python" ]]; then
    say "creating virtual environment $VENV"
    "$PYTHON" -m venv "$VENV"
fi
pip=("$VENV/bin/python" -m pip install --disable-pip-version-check -q)

want="${MODEM_TORCH:-}"
if [[ -z "$want" ]]; then
    if command -v nvidia-smi >/dev/null && nvidia-smi -L >/dev/null 2>&1; then want=cuda; else want=cpu; fi
fi
have=$("$VENV/bin/python" -c 'import torch; print("cuda" if torch.version.cuda else "cpu")' 2>/dev/null || true)
if [[ "$have" != "$want" ]]; then
    say "installing PyTorch $TORCH_VERSION ($want build)"
    # the other build of the same version (2.13.0+cpu satisfies torch==2.13.0): remove it first
    [[ -n "$have" ]] && "$VENV/bin/python" -m pip uninstall -y -q torch
    if [[ "$want" == cpu ]]; then
        # The CPU wheels carry a +cpu local version, which pip prefers to PyPI's CUDA build.
        # --no-deps: torch's own dependencies come from the usual index in the next step.
        index="${MODEM_TORCH_INDEX:-https://download.pytorch.org/whl/cpu}"
        "${pip[@]}" --no-deps --retries 1 "torch==$TORCH_VERSION" --extra-index-url "$index"
    elif [[ -n "${MODEM_TORCH_INDEX:-}" ]]; then
        "${pip[@]}" "torch==$TORCH_VERSION" --index-url "$MODEM_TORCH_INDEX"
    else
        "${pip[@]}" "torch==$TORCH_VERSION"  # PyPI's Linux wheel is a CUDA build
    fi
fi

# torch.compile's inductor (compile=true) builds C++ / Triton code at run time: it needs a C
# compiler and the Python headers. Installed with the CUDA build; on a CPU, compile=true needs
# them too (docs/install.md)
if [[ "$want" == cuda && -z "${MODEM_SKIP_APT:-}" ]] && command -v apt-get >/dev/null; then
    headers=$("$VENV/bin/python" -c 'import sysconfig; print(sysconfig.get_paths()["include"])')
    if ! command -v cc >/dev/null || [[ ! -f "$headers/Python.h" ]]; then
        pyver=$("$VENV/bin/python" -c 'import sys; print("%d.%d" % sys.version_info[:2])')
        say "installing a C compiler and the Python $pyver headers for torch.compile"
        sudo_cmd=""
        [[ $(id -u) -ne 0 ]] && sudo_cmd="sudo"
        $sudo_cmd apt-get update -qq
        DEBIAN_FRONTEND=noninteractive $sudo_cmd apt-get install -y -qq --no-install-recommends build-essential "python$pyver-dev"
    fi
fi

say "installing modem[$extras]"
"${pip[@]}" -c requirements/constraints.txt -e ".[$extras]"
got=$("$VENV/bin/python" -c 'import torch; print("cuda" if torch.version.cuda else "cpu")')
if [[ "$got" != "$want" ]]; then
    echo "warning: wanted a $want build of PyTorch but got a $got build; see docs/install.md" >&2
fi
"$VENV/bin/python" -c 'import modem, torch; print(f"modem {modem.__version__}, torch {torch.__version__}, threads {torch.get_num_threads()}")'
