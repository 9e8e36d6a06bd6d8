#!/usr/bin/env bash
# Both comparisons on one GPU in one short lease: the runs start in the background, share the card and the host's
# cores, stop at TIME_LIMIT seconds (checkpoints kept: running `launch` again resumes the compare.py groups; the
# direct train_graph.py runs of `main` start afresh and resume with `train_graph.py --resume <run>`), and
# `collect` packs their folders, checkpoints left out, into one archive for `compare.py report`. docs/benchmarks.md and
# docs/results.md give what each phase measured and on which card.
#
#   bash recipes/gpu_comparison.sh bench    # RodManipulator env-steps/s against the number of worlds (card alone)
#   bash recipes/gpu_comparison.sh launch   # the training runs, in the background (setsid: they outlive the shell)
#   bash recipes/gpu_comparison.sh tests    # python -m pytest -m gpu, beside the runs
#   bash recipes/gpu_comparison.sh wait     # until every run `launch` started has stopped (or WAIT seconds passed)
#   bash recipes/gpu_comparison.sh collect  # $OUT/gpu_runs.tar.gz (no checkpoints) and the logs
#   bash recipes/gpu_comparison.sh pack     # the checkpoints as $OUT/checkpoints.tgz.part-NN, 15 MiB each
#   bash recipes/gpu_comparison.sh unpack DIR   # on a fresh machine: DIR's collect archive and pack parts into
#                                               # runs/gpu, so that `launch` resumes where the last lease stopped
#                                               # (DIR absolute or relative to the repository root)
#
# Knobs (environment): OUT (where results go, default runs/gpu/out), TIME_LIMIT (seconds each run may train, default
# 1100), DEVICE (default cuda:0), WAIT (seconds `wait` waits at most, default 600), RUNS (the groups `launch` starts,
# default all: main graph_qp graph_qp_upf1 sac_sb3_defaults graph graph_upf1 graph_upf1_lr graph_upf1_lr_ln sac_sb3 rod_sac
# rod_graph rod_demo rod_turn), WORLDS (the bench's sizes, default "64 1024 4096 16384").
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-runs/gpu/out}
TIME_LIMIT=${TIME_LIMIT:-1100}
DEVICE=${DEVICE:-cuda:0}
RUNS=${RUNS:-main graph_qp graph_qp_upf1 sac_sb3_defaults graph graph_upf1 graph_upf1_lr graph_upf1_lr_ln sac_sb3 rod_sac rod_graph rod_demo rod_turn}
ROOT=runs/gpu
LOGS=$ROOT/logs
mkdir -p "$OUT" "$LOGS"
export PYTHONUNBUFFERED=1

start() {  # start NAME COMMAND...: a run in its own session, single-threaded, logging to $LOGS/NAME.log
    local name=$1; shift
    OMP_NUM_THREADS=1 setsid nohup "$@" >"$LOGS/$name.log" 2>&1 </dev/null &
    echo "$!" >>"$LOGS/pids"
    echo "started $name (pid $!)"
}

case ${1:?phase: bench, launch, tests, wait, collect, pack or unpack} in
bench)
    bench() {
        # shellcheck disable=SC2086  # WORLDS is a list of numbers
        python recipes/bench/bench_rod_manipulator.py --device "$DEVICE" --worlds ${WORLDS:-64 1024 4096 16384} "$@" \
            --output "$OUT/rod_manipulator_gpu.json" 2>&1 | tee -a "$OUT/rod_manipulator_gpu.txt"
    }
    bench || { echo "the CUDA-graph run failed: again with --no-capture"; bench --no-capture; }
    ;;
launch)
    # one GPU sampler per machine: a second `launch` (resuming) leaves the first sampling and appending
    sampler=$(cat "$LOGS/nvidia_smi.pid" 2>/dev/null || true)
    if [[ -z $sampler ]] || ! kill -0 "$sampler" 2>/dev/null; then
        setsid nohup nvidia-smi --query-gpu=timestamp,utilization.gpu,memory.used --format=csv -l 30 \
            >>"$LOGS/nvidia_smi.csv" 2>&1 </dev/null &
        echo "$!" >"$LOGS/nvidia_smi.pid"
    fi
    chosen() { [[ " $RUNS " == *" $1 "* ]]; }
    if chosen main; then  # CartStemContact: the README's main job on the GPU and the same command on the host's CPU
        start main_job_cuda timeout -s INT -k 60 "$TIME_LIMIT" python recipes/train_graph.py --env.device "$DEVICE" \
            --logger.root "$ROOT/main_job_cuda" --logger.no-progress
        start main_job_cpu timeout -s INT -k 60 "$TIME_LIMIT" python recipes/train_graph.py \
            --logger.root "$ROOT/main_job_cpu" --logger.no-progress
    fi
    cart_graph() {  # cart_graph NAME METHOD: a CartStemContact graph row at the paper's sizes (3x512), 5 stacked seeds
        start "cart_$1" python recipes/compare.py run --methods "$2" --seeds 0 1 2 3 4 --stack 5 --frames "$2=100000" \
            --num-cells 512 --depth 3 --device "$DEVICE" --backend local --jobs 1 --time-limit "$TIME_LIMIT" \
            --root "$ROOT/cart_stem_contact"
    }
    chosen graph_qp && cart_graph graph_qp graph-qp  # graph + QP at the method's 1/6 update per env step per agent
    # that at 1 gradient step per env step per learned agent (Evaluators, external)
    chosen graph_qp_upf1 && cart_graph graph_qp_upf1 graph-qp-upf1
    if chosen sac_sb3_defaults; then  # the project's SAC with Stable-Baselines3's defaults, five stacked seeds
        start cart_sac_sb3_defaults python recipes/compare.py run --methods sac-sb3-defaults --seeds 0 1 2 3 4 \
            --stack 5 --device "$DEVICE" --backend local --jobs 1 --time-limit "$TIME_LIMIT" \
            --root "$ROOT/cart_stem_contact"
    fi
    chosen graph && cart_graph graph graph  # graph with SAC internal agents at the method's 1/6
    # that at 1 gradient step per env step per agent; that with every agent's learning rate
    # at SB3's 3e-4 (solved on the CPU at 2x128); that with layer normalisation in the critics (one run of
    # graph_upf1_lr's stack diverged on an H100, 2026-12-22: docs/method.md#decision-14-critic-layer-normalisation)
    chosen graph_upf1 && cart_graph graph_upf1 graph-upf1
    chosen graph_upf1_lr && cart_graph graph_upf1_lr graph-upf1-lr3e-4
    chosen graph_upf1_lr_ln && cart_graph graph_upf1_lr_ln graph-upf1-lr3e-4-ln
    if chosen sac_sb3; then  # the reference's SB3-settings SAC, with and without terminal time-outs, five stacked seeds
        start cart_sac_sb3 python recipes/compare.py run --methods sac-sb3 sac-sb3-terminal --seeds 0 1 2 3 4 \
            --frames sac-sb3=150000 sac-sb3-terminal=150000 --stack 5 --device "$DEVICE" --backend local --jobs 2 \
            --time-limit "$TIME_LIMIT" --root "$ROOT/cart_stem_contact"
    fi
    rod=(--task rod_manipulator --seeds 0 1 2 3 4 --num-envs 32 --eval-interval 3000 --eval-episodes 50
         --device "$DEVICE" --backend local --time-limit "$TIME_LIMIT" --root "$ROOT/rod_manipulator")
    if chosen rod_sac; then  # RodManipulator SAC with and without the distance term, five stacked seeds each
        start rod_sac python recipes/compare.py run --methods sac sac-no-distance --stack 5 --jobs 2 "${rod[@]}"
    fi
    if chosen rod_graph; then  # RodManipulator graph + expert options (SAC internal agents; the reference's
        # Evaluators, and the categorical ones with the rule warm-up and Huber critics), one process per seed
        start rod_graph python recipes/compare.py run --methods graph-expert graph-expert-categorical-rule-warmup-huber \
            --jobs 10 "${rod[@]}"
    fi
    if chosen rod_demo; then  # RodManipulator with the demonstrator's warm-up: SAC (SB3 defaults, five stacked seeds)
        start rod_demo python recipes/compare.py run --methods sac-sb3-defaults-demo --stack 5 --jobs 1 "${rod[@]}"
    fi
    if chosen rod_turn; then  # RodManipulator, the Evaluators alone over the scripted turn (reference, categorical,
        # categorical with the rule warm-up and the Huber critics, and that without the warm-up)
        start rod_turn python recipes/compare.py run --methods graph-turn graph-turn-categorical \
            graph-turn-categorical-rule-warmup-huber graph-turn-categorical-huber --jobs 16 "${rod[@]}"
    fi
    ;;
tests)
    python -m pytest -m gpu -q -W ignore::DeprecationWarning --ignore=tests/test_ray_runner.py tests/ 2>&1 \
        | tee "$OUT/gpu_tests.txt"
    ;;
wait)
    running() { local pid; for pid in $(cat "$LOGS/pids" 2>/dev/null); do kill -0 "$pid" 2>/dev/null && echo "$pid"; done; }
    deadline=$((SECONDS + ${WAIT:-600}))
    while [[ -n $(running) ]] && ((SECONDS < deadline)); do sleep 10; done
    if [[ -n $(running) ]]; then echo "still running: $(running | tr '\n' ' ')"; else echo "every run has stopped"; fi
    ;;
collect)
    tar -czf "$OUT/gpu_runs.tar.gz" --exclude=checkpoint.pt --exclude=out "$ROOT" || [ $? -eq 1 ]  # 1: a file grew
    ls -la "$OUT"
    ;;
pack)  # files come back from the device machine up to 16 MiB each: the checkpoints (replay buffers included), split
    find "$ROOT" -name checkpoint.pt -print0 | tar -czf - --null -T - | split -b 15M -d - "$OUT/checkpoints.tgz.part-"
    ls -la "$OUT"
    ;;
unpack)
    from=${2:?unpack needs the folder that holds gpu_runs.tar.gz and the checkpoints.tgz.part-NN files}
    tar -xzf "$from/gpu_runs.tar.gz"
    cat "$from"/checkpoints.tgz.part-* | tar -xzf -
    find "$ROOT" -name checkpoint.pt | wc -l | xargs echo "checkpoints unpacked:"
    ;;
*)
    echo "unknown phase $1" >&2; exit 2
    ;;
esac
