#!/usr/bin/env bash
# The powered review experiment (issue 17, plan in docs/review.md): ER vs ER-RWLA vs ER-RULA vs
# ER-RWLA with the paper's band rule on libero_object, protocol cpu_powered, seeds 1 21 42.
#
#   bash scripts/powered_experiment.sh              # every phase, each resumable: rerun to continue
#   bash scripts/powered_experiment.sh train        # one phase: demos ingest train matrix reference localise adapt review report
#
# Every phase skips what is already done (demo shards, content-hashed ingest, resume.pt, the
# review's episode cache), so a killed run, or a new session on a bare machine after
# `bash scripts/setup.sh`, continues with the same command.  Logs go to logs/powered/.
# Environment: SEEDS (default "1 21 42"), WORKERS (rollout processes, default 2).
set -euo pipefail
cd "$(dirname "$0")/.."
export MUJOCO_GL=${MUJOCO_GL:-egl} PYOPENGL_PLATFORM=${PYOPENGL_PLATFORM:-${MUJOCO_GL:-egl}}
export HF_HUB_OFFLINE=1 TRANSFORMERS_OFFLINE=1 TOKENIZERS_PARALLELISM=false
SEEDS=${SEEDS:-"1 21 42"}
WORKERS=${WORKERS:-2}
P=(--protocol cpu_powered --suite libero_object)
LL=.venv/bin/lifelong
RUNS=runs/cpu_powered/libero_object
LOGS=logs/powered
mkdir -p "$LOGS"
PHASES=${*:-demos ingest train localise adapt review matrix reference report}
log() { echo "[$(date -u +%H:%M:%S)] $*"; }

task_files() {  # the demo file of each protocol task, in stage order
    .venv/bin/python - <<'PY'
from pipeline.demos.outdir import demo_file_path
from pipeline.protocols import get_protocol
from pipeline.sim.suites import get_task
cfg = get_protocol("cpu_powered", "libero_object")
for t in cfg.tasks:
    print(demo_file_path(cfg.demos.out_dir, cfg.suite, get_task(cfg.suite, t).name))
PY
}

for phase in $PHASES; do
    case $phase in
    demos)
        log "demos: 20 DART demos x 5 tasks ($WORKERS workers)"
        $LL generate "${P[@]}" --workers "$WORKERS" --no-progress 2>&1 | sed -u '/WARNING/d' > "$LOGS/demos.log" ;;
    ingest)
        log "ingest: one arrival stage per task file"
        mapfile -t files < <(task_files)
        $LL ingest "${P[@]}" "${files[@]}" 2>&1 | sed -u '/WARNING/d' > "$LOGS/ingest.log" ;;
    train)
        # One torch thread per seed, all seeds at once: two 1-thread trainers do ~1.5x the samples
        # per second of one 2-thread trainer on 2 cores (docs/policy.md, train_throughput).
        # No evaluation here: the lifelong success matrix is the `matrix` phase, run on the saved
        # stage checkpoints, so training never waits on rollouts.
        log "train: ER, seeds $SEEDS in parallel"
        pids=()
        for s in $SEEDS; do
            $LL train "${P[@]}" --algorithm er --seed "$s" --run-dir "$RUNS/er/seed$s" --no-progress \
                --set train.num_threads=1 > "$LOGS/train_seed$s.log" 2>&1 &
            pids+=($!)
        done
        for pid in "${pids[@]}"; do wait "$pid"; done ;;
    matrix)
        # The lifelong success matrix (FWT/NBT/AUC) of the first seed, measured on its saved stage
        # checkpoints: 10 episodes per seen task on the deployment init states.  Its episodes go to
        # the review's cache, so the review's base tests of stage_04 reuse the last row's.
        s=${SEEDS%% *}
        log "matrix: ER seed $s, every stage checkpoint on the tasks seen by then"
        $LL train "${P[@]}" --algorithm er --seed "$s" --run-dir "$RUNS/er/seed$s" --no-progress --evaluate-stages \
            --workers "$WORKERS" --set train.num_threads=1 --episode-cache "$RUNS/review/episodes" \
            > "$LOGS/matrix.log" 2>&1 ;;
    reference)
        # The multitask reference on the same demos (issue 17: ER must land below it), evaluated
        # like the matrix: 10 episodes per task on the deployment init states, cached, so the
        # parity arms (issue 20) pair with them.  Two of them: the same 3 epochs as one ER stage
        # (fewer gradient steps than the whole ER run), and ER's total epochs (3 per stage x 5
        # stages = 15), the converged reference.
        s=${SEEDS%% *}
        log "reference: multitask on the same demos, seed $s, 3 and 15 epochs"
        $LL train "${P[@]}" --algorithm multitask --seed "$s" --run-dir "$RUNS/multitask/seed$s" --no-progress \
            --evaluate-stages --workers "$WORKERS" --set train.num_threads=1 --episode-cache "$RUNS/review/episodes" \
            > "$LOGS/reference.log" 2>&1
        $LL train "${P[@]}" --algorithm multitask --seed "$s" --run-dir "$RUNS/multitask_15ep/seed$s" --no-progress \
            --evaluate-stages --workers "$WORKERS" --set train.num_threads=2 --set train.n_epochs=15 \
            --episode-cache "$RUNS/review/episodes" > "$LOGS/reference_15ep.log" 2>&1 ;;
    localise)
        log "localise: review rollouts of every scenario (cached for the review) + the divergence table"
        ckpts=(); for s in $SEEDS; do ckpts+=("$RUNS/er/seed$s/checkpoints/stage_04.pt"); done
        .venv/bin/python benchmarks/divergence_localisation.py "${P[@]}" --workers "$WORKERS" \
            --checkpoints "${ckpts[@]}" --out results/cpu_powered/libero_object/divergence_summary.json \
            2>&1 | sed -u '/WARNING/d' | tee "$LOGS/localise.log" ;;
    adapt)
        log "adapt: every adaptation start on the reviews' retrieved demos (2 epochs, no rendering)"
        ckpts=(); for s in $SEEDS; do ckpts+=("$RUNS/er/seed$s/checkpoints/stage_04.pt"); done
        .venv/bin/python benchmarks/adaptation_start.py "${P[@]}" --workers "$WORKERS" --epochs 2 \
            --checkpoints "${ckpts[@]}" --out results/cpu_powered/libero_object/adaptation_start.json \
            2>&1 | sed -u '/WARNING/d' | tee "$LOGS/adapt.log" ;;
    review)
        for s in $SEEDS; do
            log "review: seed $s, sweep powered"
            $LL review "${P[@]}" --checkpoint "$RUNS/er/seed$s/checkpoints/stage_04.pt" --sweep powered --no-progress --skip-done \
                --set seed="$s" --set review.n_workers="$WORKERS" --set train.num_threads=2 \
                2>&1 | sed -u '/WARNING/d' > "$LOGS/review_seed$s.log"
        done ;;
    report)
        log "report: $RUNS/report, results/cpu_powered/libero_object"
        $LL report "${P[@]}" > "$LOGS/report.log" 2>&1
        mkdir -p results/cpu_powered/libero_object
        (cd "$RUNS" && find review -name '*.json' -not -path 'review/episodes/*' -print0 | \
            xargs -0 -r cp --parents -t "$OLDPWD/results/cpu_powered/libero_object")
        cp -r "$RUNS/report" results/cpu_powered/libero_object/
        # The lifelong success matrix of the first seed with FWT/NBT/AUC and the multitask rows.
        s=${SEEDS%% *}
        refs=()
        for ref in multitask multitask_15ep; do
            m="$RUNS/$ref/seed$s/success_matrix.json"
            [ -f "$m" ] && refs+=(--reference "$ref=$m")
        done
        $LL report "${P[@]}" --lifelong --run-dir "$RUNS/er/seed$s" "${refs[@]}" > "$LOGS/report_lifelong.log" 2>&1
        mkdir -p results/cpu_powered/libero_object/lifelong
        cp "$RUNS/er/seed$s/report/lifelong.md" "$RUNS/er/seed$s/report/lifelong.csv" results/cpu_powered/libero_object/lifelong/
        cp "$RUNS/er/seed$s/success_matrix.json" "results/cpu_powered/libero_object/lifelong/er_seed${s}_success_matrix.json"
        for ref in multitask multitask_15ep; do
            m="$RUNS/$ref/seed$s/success_matrix.json"
            [ -f "$m" ] && cp "$m" "results/cpu_powered/libero_object/lifelong/${ref}_seed${s}_success_matrix.json"
        done ;;
    *) echo "unknown phase $phase (demos ingest train matrix reference localise adapt review report)" >&2; exit 2 ;;
    esac
done
log "done: $PHASES"
