#!/usr/bin/env bash
# Offline quickstart: synthetic ALFRED-format data -> shards -> a small T5 -> metrics table.
# Run from the repository root after installing (see README.md). A few CPU minutes.
set -euo pipefail
export HF_HUB_OFFLINE=1
export JAX_PLATFORMS=${JAX_PLATFORMS:-cpu}   # a CPU run, also where libtpu is installed
raw=${RAW:-data/synthetic_raw}
out=${OUT:-data/synthetic}
workdir=${WORKDIR:-runs/quickstart}
python -m alfsum_jax.data.synthetic --out "$raw" --num_train 600 --num_valid 40
python -m alfsum_jax.data.preprocess --alfred_root "$raw/json_2.1.0" --split_file "$raw/oct21.json" \
  --out "$out" --spm_vocab_size 600
python -m alfsum_jax.main --config "configs/quickstart.py:data_dir=$out" --workdir "$workdir" "$@"
