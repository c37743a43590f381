#!/usr/bin/env bash
# CI's SLURM step: a subset of the DAG on a real single-node SLURM (.ci/local_slurm.sh) through
# the profile workflow/profiles/slurm, in a fresh copy of the project with an empty results/.
#
#   .ci/slurm_step.sh <folder of the local run to compare with, e.g. the repo root>
#
# Checks, and fails on the first that does not hold:
#   1. every job of the subset runs as a SLURM job and succeeds;
#   2. its artifacts (tables, exported predictors, Monte Carlo batches, a SUMO one among them)
#      are byte-identical to the same targets of the local run, and no SUMO process is left;
#   3. `snakemake -n` through the profile then has nothing to do;
#   4. a Monte Carlo batch cancelled mid-run (scancel) leaves no partial output, and a rerun
#      completes only what is missing.
# The daemons are stopped on exit, pass or fail.
set -euo pipefail
here=$(cd "$(dirname "$0")/.." && pwd)
local_run=$(cd "${1:?usage: $0 <folder of the local run>}" && pwd)
G1_MAT=$(realpath "${MIXEDPLATOON_G1_MAT:-$here/../shared/data/G1.mat}")
PUBLISHED_DIR=$(realpath "${MIXEDPLATOON_PUBLISHED_DIR:-$here/../shared/data/published}")
say() { echo "slurm_step: $*"; }

# The subset: ingest, identification and the GP models of one variant, and a few batches of
# one Monte Carlo cell (their paths: workflow/rules/monte_carlo.smk).
VARIANT=consistent
COMPARED=(
    "results/$VARIANT/identify/tf.json" "results/$VARIANT/identify/arx.json"
    "results/$VARIANT/identify/arx_rmse.csv"
    "results/$VARIANT/gp/exact.npz" "results/$VARIANT/gp/sparse.npz"
    "results/$VARIANT/gp/residuals.npz"
)
CELL="results/$VARIANT/safety/stress_braking/batches/nominal_gp_sample_p0.95"
COMPARED+=("$CELL/batch0/rows.csv" "$CELL/batch1/rows.csv")
# One SUMO batch (issue 23): SUMO's Krauss HV, its noise seeded by the runs' seeds, must give the
# same bytes on a SLURM node as locally; no SUMO process may outlive it.
SUMO_CELL="results/$VARIANT/safety/stress_braking/batches/nominal_sumo_krauss_p0.95"
COMPARED+=("$SUMO_CELL/batch0/rows.csv")
CANCELLED="$CELL/batch1/rows.csv"        # cancelled mid-run in step 4, then rerun

trap '"$here/.ci/local_slurm.sh" stop' EXIT
"$here/.ci/local_slurm.sh" start

work=$(mktemp -d /tmp/mixedplatoon-slurm.XXXXXX)
say "project copy in $work (its files, no results)"
(cd "$here" && git ls-files -z -co --exclude-standard) | (cd "$here" && xargs -0 cp --parents -t "$work")
cd "$work"
# (--config last: it takes every word after it)
run() { snakemake --profile workflow/profiles/slurm "$@" \
            --config raw_mat="$G1_MAT" published_dir="$PUBLISHED_DIR"; }

say "1. the subset through SLURM"
start=$SECONDS
run "${COMPARED[@]}" 2>&1 | tee subset.log
submitted=$(grep -c "submitted with SLURM jobid" subset.log || true)
[[ $submitted -gt 0 ]] || { say "no job went through SLURM"; exit 1; }
say "subset done in $(( SECONDS - start )) s: $submitted SLURM job(s)"
if pgrep -x sumo >/dev/null || pgrep -x netconvert >/dev/null; then
    say "a SUMO process (sumo, netconvert) is still running after the subset"; exit 1
fi

say "2. byte-identical to the local run"
for target in "${COMPARED[@]}"; do
    cmp "$target" "$local_run/$target" || { say "differs from the local run: $target"; exit 1; }
done
say "${#COMPARED[@]} artifacts identical"

say "3. nothing left to do"
plan=$(run -n "${COMPARED[@]}" 2>&1)
grep -q "Nothing to be done" <<<"$plan" || { echo "$plan" | tail -20; say "jobs still planned"; exit 1; }

if [[ -n $CANCELLED ]]; then
    say "4. cancel a running Monte Carlo batch ($CANCELLED), then rerun"
    rm -f "$(dirname "$CANCELLED")"/*
    run "$CANCELLED" >cancel.log 2>&1 &
    snake=$!
    for _ in $(seq 1 120); do
        id=$(squeue -h -t R -o %i 2>/dev/null | head -n 1)
        [[ -n $id ]] && break
        sleep 1
    done
    [[ -n ${id:-} ]] || { tail -20 cancel.log; say "the batch never started running"; exit 1; }
    sleep 2
    scancel "$id"
    if wait "$snake"; then tail -20 cancel.log; say "snakemake did not see the cancelled job fail"; exit 1; fi
    left=$(ls -A "$(dirname "$CANCELLED")" 2>/dev/null || true)
    [[ -z $left ]] || { say "the cancelled batch left files behind: $left"; exit 1; }
    plan=$(run -n "${COMPARED[@]}" "$CANCELLED" 2>&1)
    planned=$(grep -cE "^rule |^localrule " <<<"$plan" || true)
    [[ $planned -eq 1 ]] || { echo "$plan" | tail -30; say "expected 1 job to rerun, planned $planned"; exit 1; }
    run "$CANCELLED"
    cmp "$CANCELLED" "$local_run/$CANCELLED" || { say "rerun batch differs from the local run"; exit 1; }
    say "the cancelled batch left nothing behind; the rerun made only it, identical to the local one"
fi
say "done"
