#!/usr/bin/env bash
# Reproduce every shipped checkpoint on a CPU: collect the datasets, train all methods,
# copy the results into assets/checkpoints/. Every step resumes when rerun.
#
#   scripts/train_all.sh [--data DIR] [--runs DIR] [--tasks "cosine drum duck"] [--methods "..."]
#
# Defaults: data/ and runs/ in the repository, all tasks and methods. One torch thread per
# process (OMP_NUM_THREADS=1): on a two-core machine two such runs side by side are faster
# than one run with two threads.
set -euo pipefail
cd "$(dirname "$0")/.."
DATA=data
RUNS=runs
TASKS="cosine drum duck"
METHODS="diff_control image_bc bcz_lstm modattn"
while [ $# -gt 0 ]; do
  case "$1" in
    --data) DATA=$2; shift 2 ;;
    --runs) RUNS=$2; shift 2 ;;
    --tasks) TASKS=$2; shift 2 ;;
    --methods) METHODS=$2; shift 2 ;;
    -h|--help) sed -n '2,10p' "$0"; exit 0 ;;
    *) echo "train_all.sh: unknown option $1 (try --help)" >&2; exit 2 ;;
  esac
done
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}
DC=${DIFFCONTROL:-diffcontrol}

ship() {  # ship TASK METHOD RUN_DIR: the inference checkpoint, without the resume state
  local dest="assets/checkpoints/$1/$2"
  mkdir -p "$dest"
  cp "$3/config.json" "$3/model.safetensors" "$3/train_log.jsonl" "$dest/"
  echo "shipped $dest ($(du -sh "$dest" | cut -f1))"
}

for task in $TASKS; do
  if [ "$task" = cosine ]; then
    # diff_control trains the base Diffusion Policy first (stage 1, into .../base).
    "$DC" train --task cosine --method diff_control --out "$RUNS/cosine/diff_control"
    ship cosine diffusion_policy "$RUNS/cosine/diff_control/base"
    ship cosine diff_control "$RUNS/cosine/diff_control"
    continue
  fi
  # The drum's demonstrations ask for 1-5 strikes, 60 episodes per count (the counting
  # experiment; docs/scenes.md). BID's weak model is the base's checkpoint a fifth of the way
  # through its run (--keep-step), shipped as diffusion_policy/early/.
  case "$task" in
    drum) COLLECT=(--counts 1,2,3,4,5 --episodes 300); KEEP=2000 ;;
    *) COLLECT=(); KEEP=3200 ;;
  esac
  "$DC" collect --task "$task" --out "$DATA/$task.zarr" "${COLLECT[@]}"
  for method in $METHODS; do
    EXTRA=()
    [ "$method" = diff_control ] && EXTRA=(--keep-step "$KEEP")
    "$DC" train --task "$task" --method "$method" --data "$DATA/$task.zarr" \
      --out "$RUNS/$task/$method" --half "${EXTRA[@]}"
    if [ "$method" = diff_control ] && [ "$task" = drum ]; then
      # The drum's diffusion policies ship with 24-step windows, fine-tuned from these W = 16
      # runs (docs/evaluation.md, "A 24-step window as a fine-tune"); BID's weak model is the
      # W = 24 fine-tune's step 1000. The base trains in float32 and is halved to ship.
      "$DC" train --task drum --method diffusion_policy --data "$DATA/$task.zarr" --window 24 \
        --init-from "$RUNS/drum/diff_control/base" --steps 4000 --lr 5e-4 --keep-step 1000 \
        --out "$RUNS/drum/w24_dp"
      "$DC" train --task drum --method diff_control --data "$DATA/$task.zarr" --window 24 \
        --base "$RUNS/drum/w24_dp" --init-from "$RUNS/drum/diff_control" --init-transition-only \
        --steps 12000 --lr 1e-3 --half --out "$RUNS/drum/w24_dc"
      rm -rf assets/checkpoints/drum/diffusion_policy
      python scripts/halve_checkpoint.py "$RUNS/drum/w24_dp" assets/checkpoints/drum/diffusion_policy
      python scripts/halve_checkpoint.py "$RUNS/drum/w24_dp/step_1000" \
        assets/checkpoints/drum/diffusion_policy/early
      ship drum diff_control "$RUNS/drum/w24_dc"
      continue
    fi
    if [ "$method" = diff_control ]; then
      ship "$task" diffusion_policy "$RUNS/$task/diff_control/base"
      early="assets/checkpoints/$task/diffusion_policy/early"
      mkdir -p "$early"
      cp "$RUNS/$task/diff_control/base/step_$KEEP/"* "$early/"
    fi
    if [ "$method" = diff_control ] && [ "$task" = duck ]; then
      # The duck's Diff-Control ships with 24-step windows on a base that never saw the board
      # (docs/evaluation.md, "The shipped duck Diff-Control: a base trained on clear frames"):
      # the same demonstrations without the occluder, a Diffusion Policy trained on them (the
      # paper's regime) and fine-tuned to W = 24; then a W = 24 transition model trained with
      # the board on the board-trained W = 24 pair, and stage two again on the clear base. It
      # ships with its transition model used only where its frame is the blocked view
      # (docs/evaluation.md, "The transition model where the camera is blocked").
      "$DC" collect --task duck --out "$DATA/duck_clear.zarr" --occlusion-fraction 0
      "$DC" train --task duck --method diffusion_policy --data "$DATA/duck_clear.zarr" \
        --out "$RUNS/duck/clear_dp" --half
      "$DC" train --task duck --method diffusion_policy --data "$DATA/duck_clear.zarr" --window 24 \
        --init-from "$RUNS/duck/clear_dp" --steps 4000 --lr 5e-4 --keep-step 1000 \
        --out "$RUNS/duck/w24clear_dp"
      "$DC" train --task duck --method diffusion_policy --data "$DATA/duck.zarr" --window 24 \
        --init-from "$RUNS/duck/diff_control/base" --steps 4000 --lr 5e-4 --out "$RUNS/duck/w24_dp"
      "$DC" train --task duck --method diff_control --data "$DATA/duck.zarr" --window 24 \
        --base "$RUNS/duck/w24_dp" --init-from "$RUNS/duck/diff_control" --init-transition-only \
        --steps 12000 --lr 1e-3 --half --out "$RUNS/duck/w24_dc"
      "$DC" train --task duck --method diff_control --data "$DATA/duck.zarr" --window 24 \
        --base "$RUNS/duck/w24clear_dp" --init-from "$RUNS/duck/w24_dc" --init-transition-only \
        --steps 8000 --lr 1e-3 --half --transition-when blocked --out "$RUNS/duck/w24clear_dc"
      clear="assets/ablations/duck/clear_base_w24/diffusion_policy"
      rm -rf "$clear"
      python scripts/halve_checkpoint.py "$RUNS/duck/w24clear_dp" "$clear"
      python scripts/halve_checkpoint.py "$RUNS/duck/w24clear_dp/step_1000" "$clear/early"
      ship duck diff_control "$RUNS/duck/w24clear_dc"
      continue
    fi
    ship "$task" "$method" "$RUNS/$task/$method"
  done
done
