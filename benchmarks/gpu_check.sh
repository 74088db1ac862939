#!/usr/bin/env bash
# The prepared GPU check of tibin: the CUDA code path (`--device cuda --taichi-arch cuda`) end to
# end, in one short run on a machine with an NVIDIA GPU. CI never runs it (CI has no GPU).
#
# Steps, in order of importance; each has its own time limit, cut to what is left of
# GPU_CHECK_BUDGET_S (default 420 s for all of them), so partial results still come back:
#   info     (steps.txt) nvidia-smi, the Python, torch, Taichi and numpy versions, torch.cuda.is_available()
#   tests    the kernel / env / policy tests on Taichi's cuda backend (TIBIN_TEST_TAICHI_ARCH, the
#            engines' torch tensors on the CPU): the kernels against the NumPy oracle, resume equality,
#            and tests/test_backends.py: one workload on cuda (torch CUDA tensors) against the CPU
#   train-a  the README's main job on the GPU: scripts/train_taichi.py --device cuda --taichi-arch
#            cuda (defaults otherwise: paper-m1, 256 bins, 1.5 M steps), its final table vs ep-priority
#   env      benchmarks/env_throughput.py --taichi-arch cuda --bins 1024 8192 (paper-m1)
#   train-b  training throughput at scale: 4096 bins, 2 M steps, no evaluation
#   dist     torchrun (nccl on the GPU, one process per GPU): a short run stopped after 4 updates,
#            then dist-resume continues it from latest.pt
#   group    scripts/group_baseline.py on the GPU from pretrained:pct-stable (pct under stable,
#            GPU_CHECK_GROUPS groups of 8 bins, default 1024 = 8,192 bins), stopped after 60 s:
#            its steps/s per iteration, to size a pct-stable training run on a GPU (issue 17)
#   env-cpu  the same machine's CPU as the baseline of `env` (--taichi-arch cpu --bins 1024)
# Results go to $OUT (default results/gpu-check), 11 files: steps.txt (the info, then one line per
# step: rc, seconds), one log per step, env_cuda.json and env_cpu.json.
#
# The GPU machine of this workplace has no network and no Taichi, tyro or gymnasium, so their
# cp312 wheels travel with the working tree. Prepare them once on the CPU machine:
#   bash benchmarks/gpu_check.sh --wheels      # into .whl/ (git-ignored, ~57 MB), the .venv's versions
# then run it there with `.whl` carried:   bash benchmarks/gpu_check.sh   (about 8 minutes at most;
# with the `device` tool: carry [".whl"], timeout_s 540, OUT is set there)
# A dry run of the same steps on this machine's CPU (slow; a check of the script itself):
#   PYTHON=.venv/bin/python GPU_CHECK_ARCH=cpu OUT=/tmp/gpu-check GPU_CHECK_TRAIN_STEPS=70000 GPU_CHECK_GROUPS=8 \
#       bash benchmarks/gpu_check.sh
set -uo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."

WHEELS=.whl
if [ "${1:-}" = "--wheels" ]; then
    set -e
    PY=${PYTHON:-.venv/bin/python}
    pkgs=()
    for name in taichi dill tyro docstring-parser typeguard typing-extensions gymnasium farama-notifications; do
        pkgs+=("$name==$("$PY" -c "import importlib.metadata as m, sys; print(m.version(sys.argv[1]))" "$name")")
    done
    platforms=()
    for p in manylinux_2_28_x86_64 manylinux_2_27_x86_64 manylinux_2_17_x86_64 manylinux2014_x86_64 any; do
        platforms+=(--platform "$p")
    done
    rm -rf "$WHEELS" && mkdir -p "$WHEELS"
    "$PY" -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
        "${platforms[@]}" -d "$WHEELS" "${pkgs[@]}"
    echo "gpu_check: $(ls "$WHEELS" | wc -l) wheels in $WHEELS ($(du -sh "$WHEELS" | cut -f1)): ${pkgs[*]}"
    exit 0
fi

ARCH=${GPU_CHECK_ARCH:-cuda}
DEVICE=cpu
[ "$ARCH" = cuda ] && DEVICE=cuda
BUDGET_S=${GPU_CHECK_BUDGET_S:-420}
TRAIN_B_STEPS=${GPU_CHECK_TRAIN_STEPS:-2000000}
NUM_GROUPS=${GPU_CHECK_GROUPS:-1024}  # (bash reserves GROUPS)
OUT=${OUT:-results/gpu-check}
PY=${PYTHON:-python3}
mkdir -p "$OUT"
export TI_SKIP_VERSION_CHECK=ON PYTHONUNBUFFERED=1
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"
# the carried wheels, only where the packages are missing (this machine's .venv has them)
if ! "$PY" -c "import taichi, tyro, gymnasium" 2>/dev/null && compgen -G "$WHEELS/*.whl" >/dev/null; then
    site=$(mktemp -d)
    "$PY" -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --target "$site" "$WHEELS"/*.whl \
        || { echo "gpu_check: installing the wheels of $WHEELS failed" >&2; exit 1; }
    export PYTHONPATH="$PWD:$site"
fi
runs=$(mktemp -d)
t0=$(date +%s)

# step NAME LIMIT_S CMD...: run CMD under `timeout`, log to $OUT/NAME.log, record rc and seconds
step() {
    local name=$1 limit=$2
    shift 2
    local used=$(($(date +%s) - t0))
    if [ "$((BUDGET_S - used))" -lt 20 ]; then
        echo "$name skipped (budget: ${used}s of ${BUDGET_S}s used)" | tee -a "$OUT/steps.txt"
        return
    fi
    [ "$limit" -gt "$((BUDGET_S - used))" ] && limit=$((BUDGET_S - used))  # the whole run stays in budget
    echo "== $name: $*"
    local s=$(date +%s) rc=0
    timeout "$limit" "$@" >"$OUT/$name.log" 2>&1 || rc=$?
    tail -n 25 "$OUT/$name.log"
    echo "$name rc=$rc $(($(date +%s) - s))s" | tee -a "$OUT/steps.txt"
}

{
    date -u
    nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader 2>&1 || true
    "$PY" - <<'EOF'
import platform

import numpy
import taichi
import torch

print(f"python {platform.python_version()}, torch {torch.__version__}, taichi {'.'.join(map(str, taichi.__version__))}, numpy {numpy.__version__}")
print(f"torch.cuda.is_available() = {torch.cuda.is_available()}", end="")
print(f", {torch.cuda.get_device_name(0)}" if torch.cuda.is_available() else "")
EOF
} >"$OUT/steps.txt" 2>&1
cat "$OUT/steps.txt"

train=(scripts/train_taichi.py --device "$DEVICE" --taichi-arch "$ARCH" --out-dir "$runs" --quiet)
step tests 150 env TIBIN_TEST_TAICHI_ARCH="$ARCH" "$PY" -m pytest -q -n 0 -p no:cacheprovider \
    tests/test_engine_reference.py tests/test_grid_actions.py tests/test_properties.py \
    tests/test_env.py tests/test_policy.py tests/test_heuristics.py tests/test_backends.py -rfE
step train-a 200 "$PY" "${train[@]}" --exp-name gpu-a
step env 120 "$PY" benchmarks/env_throughput.py --taichi-arch "$ARCH" --device "$DEVICE" --bins 1024 8192 \
    --presets paper-m1 --reference-seconds 1 --out "$OUT/env_$ARCH.json"
step train-b 120 "$PY" "${train[@]}" --exp-name gpu-b --num-bins 4096 --total-timesteps "$TRAIN_B_STEPS" \
    --eval-interval 0 --final-eval-episodes 0
# torchrun on the GPU (nccl): one process per GPU, a short run, stopped and resumed
ngpu=$("$PY" -c "import torch; print(max(1, torch.cuda.device_count()))" 2>/dev/null || echo 1)
dist=(-m torch.distributed.run --standalone --nproc_per_node "$ngpu" scripts/train_taichi.py --device "$DEVICE"
    --taichi-arch "$ARCH" --out-dir "$runs" --quiet --exp-name gpu-dist --num-bins 256 --num-steps 32
    --total-timesteps 200000 --eval-interval 0 --final-eval-episodes 0 --save-interval 2)
step dist 90 "$PY" "${dist[@]}" --stop-after-updates 4
step dist-resume 90 "$PY" "${dist[@]}" --resume "$runs/gpu-dist-1/latest.pt"
step group 120 "$PY" scripts/group_baseline.py --init-from pretrained:pct-stable --support stable \
    --groups "$NUM_GROUPS" --group-size 8 --iterations 50 --eval-interval 0 --time-limit-s 60 \
    --device "$DEVICE" --taichi-arch "$ARCH" --out-dir "$runs/group"
if [ "$ARCH" != cpu ]; then
    step env-cpu 100 "$PY" benchmarks/env_throughput.py --taichi-arch cpu --bins 1024 --presets paper-m1 \
        --reference-seconds 1 --out "$OUT/env_cpu.json"
fi
# the steps/s of each update of the two training runs (also when one ran out of time)
for run in gpu-a gpu-b gpu-dist; do
    csv="$runs/$run-1/progress.csv"  # update, global_step, steps_per_s, lr, episodes, utilization, ...
    if [ -f "$csv" ]; then
        echo "$run steps/s per update: $(tail -n +2 "$csv" | cut -d, -f3 | cut -d. -f1 | tr '\n' ' ')" \
            | tee -a "$OUT/steps.txt"
    fi
done
if [ -f "$runs/group/progress.csv" ]; then  # iteration, steps, steps_per_s, utilization, ...
    echo "group steps/s per iteration: $(tail -n +2 "$runs/group/progress.csv" | cut -d, -f3 | cut -d. -f1 \
        | tr '\n' ' ')" | tee -a "$OUT/steps.txt"
fi
echo "gpu_check: done in $(($(date +%s) - t0))s; results in $OUT"
