#!/usr/bin/env bash
# One Table-1 text row trained from scratch on this CPU within a wall-time budget (issue 9).
#   bash launch/quality_run.sh pddl summary 2700 [extra main flags]
# Writes runs/<input>_<target>/ (checkpoints, metrics.jsonl, curves.png, eval/); re-running the
# same command resumes from the last checkpoint. The T5 uses the word vocabulary shared by all
# views (words:all, 2,646 words on ALFRED train): 2-3x fewer tokens than SentencePiece here.
# Bucket lengths per row come from SRC_BUCKETS / TGT_BUCKETS (word tokens); train batches are
# length-grouped in windows of LENGTH_GROUPING batches (0: random batches).
# DTYPE: the T5's compute dtype; by default bfloat16 where the CPU has AMX-BF16 (the train step
# runs about 2x faster there, docs/PERFORMANCE.md), float32 elsewhere (bf16 is not faster without it).
set -euo pipefail
input=${1:?input view}; target=${2:?target view}; seconds=${3:-3600}; shift 3 || true
workdir=${WORKDIR:-runs/${input}_${target}}
export HF_HUB_OFFLINE=1
if [[ -z "${DTYPE:-}" ]]; then
  if grep -qw amx_bf16 /proc/cpuinfo 2>/dev/null; then DTYPE=bfloat16; else DTYPE=float32; fi
fi
python -m alfsum_jax.main --workdir "$workdir" \
  --config "configs/t5.py:input=$input,target=$target,size=cpu_small,tokenizer=${TOKENIZER:-words:all},data_dir=${DATA_DIR:-data/alfred}" \
  --config.max_train_seconds="$seconds" --config.num_train_steps="${STEPS:-12000}" \
  --config.data.batch_size=64 --config.data.length_grouping="${LENGTH_GROUPING:-16}" --config.optimizer.learning_rate=1e-3 --config.optimizer.warmup_steps=400 \
  --config.data.source_buckets="${SRC_BUCKETS:-(24,48,64)}" --config.data.target_buckets="${TGT_BUCKETS:-(16,24,40)}" \
  --config.log_every=50 --config.eval_every=1000 --config.checkpoint_every=500 --config.progress_bar=False \
  --config.model.t5.dtype="$DTYPE" "$@"
# the eval reads the run's own config (runs/<row>/config.json), with the same overrides
python -m alfsum_jax.main --workdir "$workdir" --mode=eval "$@"
