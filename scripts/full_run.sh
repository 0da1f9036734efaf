#!/usr/bin/env bash
# The full comparison in dependency order, each step resuming where an interrupted run stopped
# (docs/sweeps.md, "In order, with the full run"): the full run's CAPE training, the MPD and OMPL rows'
# validation sweeps (the MPD rows on that network), Diffusion Policy's sweep (one training per chunk: hours
# here), their tables, then the one full run with every row at its sweep's best point (set by hand in
# evaluation/methods.py: the choice is reviewed, not automatic), each DP row on the sweep's training of its chunk.
# Usage: bash scripts/full_run.sh [RUNS_DIR]   (default: runs/)
set -euo pipefail
cd "$(dirname "$0")/.."
CAPE_SCRIPT=scripts/full_run.sh
source scripts/python_env.sh
cape_setup_venv
cape_install .
export HF_HUB_OFFLINE=1 MUJOCO_GL=egl
runs="${1:-runs}"
mkdir -p "$runs"
cape=.venv/bin/cape-reproduce
# The repository's copy of the full run's CAPE training (checkpoints/full_run/cape, where present) saves a new
# machine its 2-3 hours; a run folder with a training of its own keeps that one.
adopt=()
[[ -d checkpoints/full_run/cape ]] && adopt=(--adopt-cape-training checkpoints/full_run/cape)
$cape --full --out "$runs/results_full" --train-only cape "${adopt[@]}"
checkpoint="$runs/results_full/train/checkpoints/last/pretrained_model"
# Sweep records carried in the repository (checkpoints/full_run/results_sweep_*) join a run on the same network.
records() { [[ -d checkpoints/full_run/$1 ]] && echo --adopt-records "checkpoints/full_run/$1"; return 0; }
$cape --config sweep_mpd --out "$runs/results_sweep_mpd" --policy-path "$checkpoint" $(records results_sweep_mpd)
$cape --config sweep_ompl --out "$runs/results_sweep_ompl" $(records results_sweep_ompl)
# Diffusion Policy trainings carried in the repository (checkpoints/full_run/sweep_dp_trainings/<train dir>: the
# newest checkpoint, with its optimizer state while unfinished) resume where they stopped, unless the run folder
# has a later one.
step() { python3 -c 'import json,sys; print(json.load(open(sys.argv[1]))["step"])' "$1/checkpoints/last/training_state/training_step.json" 2>/dev/null || echo -1; }
for carried in checkpoints/full_run/sweep_dp_trainings/train_dp*/; do
  [[ -d "$carried" ]] || continue
  name=$(basename "$carried"); folder="$runs/results_sweep_dp"
  if (( $(step "$carried") > $(step "$folder/$name") )); then
    echo "[full_run] resuming $name from the repository's copy (step $(step "$carried"))"
    rm -rf "${folder:?}/$name" && mkdir -p "$folder/$name" && cp -a "$carried/checkpoints" "$folder/$name/"
    cp "$carried/$name.json" "$folder/" 2>/dev/null || true
  fi
done
$cape --config sweep_dp --out "$runs/results_sweep_dp" $(records results_sweep_dp)
for sweep in mpd dp ompl; do
  .venv/bin/cape-report "$runs/results_sweep_$sweep" --sweeps
done
# The one full run: DP (16, 8) and DP+Guidance (32, 16), the DP sweep's choice, on its trainings of those chunks.
$cape --full --out "$runs/results_full" --policy-path "$checkpoint" \
  --dp-policy-path "$runs/results_sweep_dp/dp_guidance_h16_a8" --dp-policy-path "$runs/results_sweep_dp/dp_guidance_h32_a16" \
  $(records results_full)
