#!/usr/bin/env bash
# Train on a Cloud TPU VM or a multi-host pod slice: create it, install alfsum_jax on every worker,
# copy the preprocessed data (and a local t5-base) to every worker, run the same main command on all
# workers at once (--jax_distributed: JAX finds the slice's hosts itself), then delete the TPU.
#
#   TPU_NAME=alfsum ZONE=us-central2-b ACCELERATOR=v4-8 T5_DIR=$HOME/t5-base bash launch/tpu_vm.sh all \
#     --config configs/t5.py:input=pddl,target=summary,init_from=t5-base --workdir runs/pddl_sum_tpu
#
# `all` = create setup data train. Each step also runs alone, e.g. after editing the code:
#   bash launch/tpu_vm.sh setup && bash launch/tpu_vm.sh train --config ... --workdir ...
# and `bash launch/tpu_vm.sh delete` when done (a TPU bills while it exists).
#
# Steps: create (gcloud compute tpus tpu-vm create), setup (the working tree -> ~/alfsum_jax on every
# worker, venv, `pip install -e . jax[tpu]`), data (DATA_DIR, default data/alfred, made here first with
# python -m alfsum_jax.data.preprocess, -> ~/alfsum_jax/data/alfred on every worker, the configs'
# default data_dir; T5_DIR, if set, -> ~/alfsum_jax/t5-base, hence init_from=t5-base), train (main on
# every worker, HF_HUB_OFFLINE=1), delete.
#
# Environment: TPU_NAME (default alfsum), ZONE (required), ACCELERATOR (default v4-8; v5litepod-8 for
# v5e; v4-32 etc. for a pod slice), VERSION (TPU software version; default from ACCELERATOR),
# PROJECT (default: gcloud's), SPOT=1 (a spot TPU), DATA_DIR, T5_DIR, DRY_RUN=1 (print the commands).
# Relative paths in the main arguments are relative to ~/alfsum_jax on the workers. On a multi-host
# slice (e.g. v4-32: 4 workers) every worker writes its part of each checkpoint: give a --workdir on a
# filesystem that all workers share at the same path (a Filestore/NFS mount or a gcsfuse-mounted
# bucket); metrics are written by worker 0. Single-host slices (v4-8, v5litepod-8) need nothing more.
set -euo pipefail
cd "$(dirname "$0")/.."

tpu=${TPU_NAME:-alfsum}
accelerator=${ACCELERATOR:-v4-8}
data_dir=${DATA_DIR:-data/alfred}
remote=alfsum_jax   # under the worker's home directory
case "$accelerator" in
  v6e-*) default_version=v2-alpha-tpuv6e ;;
  v5p-*) default_version=v2-alpha-tpuv5 ;;
  v5litepod-* | v5e-*) default_version=v2-alpha-tpuv5-lite ;;
  *) default_version=tpu-ubuntu2204-base ;;   # v4 and older
esac
version=${VERSION:-$default_version}

run() {   # prints the command (DRY_RUN=1) or runs it
  if [[ "${DRY_RUN:-0}" == 1 ]]; then printf '%q ' "$@"; echo; else "$@"; fi
}

new_tarball() {   # a fresh local temporary file name for one upload
  if [[ "${DRY_RUN:-0}" == 1 ]]; then echo "/tmp/alfsum_$1.tar.gz"; else mktemp "/tmp/alfsum_$1.XXXXXX.tar.gz"; fi
}

gcloud_tpu() {   # gcloud compute tpus tpu-vm VERB [ARGS...] with this TPU's zone and project
  local verb=$1
  shift
  run gcloud compute tpus tpu-vm "$verb" "$@" --zone="${ZONE:?set ZONE, e.g. ZONE=us-central2-b}" \
    ${PROJECT:+--project="$PROJECT"}
}

on_all_workers() {   # one shell command line on every worker at once
  gcloud_tpu ssh "$tpu" --worker=all --command="$1"
}

copy_to_all_workers() {   # LOCAL_TARBALL -> ~/REMOTE_TARBALL on every worker
  gcloud_tpu scp "$1" "$tpu:$2" --worker=all
}

step_create() {
  gcloud_tpu create "$tpu" --accelerator-type="$accelerator" --version="$version" ${SPOT:+--spot}
}

step_setup() {
  local tarball
  tarball=$(new_tarball src)
  # the working tree as it is (uncommitted edits included), without environments, data and runs
  run tar -czf "$tarball" --exclude=./.venv --exclude=./data --exclude=./runs --exclude=./.git \
    --exclude='*/__pycache__' --exclude=./.pytest_cache .
  copy_to_all_workers "$tarball" alfsum_src.tar.gz
  on_all_workers "set -e; mkdir -p ~/$remote && tar -xzf ~/alfsum_src.tar.gz -C ~/$remote && cd ~/$remote \
    && (test -d .venv || python3 -m venv .venv) && . .venv/bin/activate && pip install -q -U pip \
    && pip install -q -e . 'jax[tpu]' -f https://storage.googleapis.com/jax-releases/libtpu_releases.html \
    && python -c 'import jax; print(jax.process_index(), jax.local_device_count(), jax.devices()[0].device_kind)'"
  run rm -f "$tarball"
}

step_data() {
  if [[ "${DRY_RUN:-0}" != 1 && ! -f "$data_dir/manifest.json" ]]; then
    echo "no preprocessed data in $data_dir: run python -m alfsum_jax.data.preprocess --out $data_dir first" >&2
    exit 2
  fi
  local tarball
  tarball=$(new_tarball data)
  run tar -czf "$tarball" -C "$data_dir" .
  copy_to_all_workers "$tarball" alfsum_data.tar.gz
  on_all_workers "set -e; mkdir -p ~/$remote/data/alfred && tar -xzf ~/alfsum_data.tar.gz -C ~/$remote/data/alfred"
  if [[ -n "${T5_DIR:-}" ]]; then   # a save_pretrained / Hugging Face t5-base directory (the hub is not needed)
    run tar -czf "$tarball" -C "$T5_DIR" .
    copy_to_all_workers "$tarball" alfsum_t5.tar.gz
    on_all_workers "set -e; mkdir -p ~/$remote/t5-base && tar -xzf ~/alfsum_t5.tar.gz -C ~/$remote/t5-base"
  fi
  run rm -f "$tarball"
}

step_train() {
  (($# > 0)) || { echo "train: give the main arguments (--config ... --workdir ...)" >&2; exit 2; }
  local args
  args=$(printf '%q ' "$@")
  on_all_workers "cd ~/$remote && . .venv/bin/activate && HF_HUB_OFFLINE=1 \
    python -m alfsum_jax.main --jax_distributed $args"
}

step_delete() {
  gcloud_tpu delete "$tpu" --quiet
}

step=${1:?usage: tpu_vm.sh create|setup|data|train|delete|all [MAIN_ARGS...]}
shift
case "$step" in
  create) step_create ;;
  setup) step_setup ;;
  data) step_data ;;
  train) step_train "$@" ;;
  delete) step_delete ;;
  all) step_create && step_setup && step_data && step_train "$@" ;;
  *) echo "unknown step $step: expected create, setup, data, train, delete or all" >&2; exit 2 ;;
esac
