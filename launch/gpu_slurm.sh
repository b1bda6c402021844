#!/usr/bin/env bash
# SLURM batch job: one JAX process per GPU on every node, all GPUs in one mesh (data-parallel, or
# FSDP with --config.mesh.fsdp=K), the same main command in every process:
#
#   sbatch --nodes=1 launch/gpu_slurm.sh --config configs/t5.py:input=pddl,target=summary,init_from=/shared/t5-base \
#     --workdir /shared/runs/pddl_sum --config.data.data_dir=/shared/data/alfred --config.peak_flops_per_device=989e12
#
# (`--nodes=2` etc. for more nodes; 8 GPUs per node as below, or override with
# `sbatch --gpus-per-node=4 --ntasks-per-node=4 ...`: tasks per node must equal GPUs per node.)
# `srun python -m alfsum_jax.main --jax_distributed ...`: jax.distributed.initialize() reads SLURM's
# variables (coordinator = the first node, process id = SLURM_PROCID, this process's GPU =
# SLURM_LOCALID), so every task must see all the GPUs of its node: do not add --gpus-per-task or
# --gpu-bind. The workdir (orbax checkpoints from every process) and the data (preprocessed once with
# python -m alfsum_jax.data.preprocess) must be on a filesystem that every node sees. The global
# batch (--config.data.batch_size) must divide by the number of GPUs.
#
# Environment: VENV (a virtualenv with `pip install -e . 'jax[cuda12]'`, default ./.venv), REPO (the
# checkout, default: the directory sbatch was called from), DRY_RUN=1 (print the srun command only).
#SBATCH --job-name=alfsum
#SBATCH --nodes=1
#SBATCH --ntasks-per-node=8
#SBATCH --gpus-per-node=8
#SBATCH --cpus-per-task=8
#SBATCH --time=08:00:00
#SBATCH --output=%x-%j.out
set -euo pipefail
(($# > 0)) || { echo "usage: sbatch launch/gpu_slurm.sh MAIN_ARGS... (--config ... --workdir ...)" >&2; exit 2; }
repo=${REPO:-${SLURM_SUBMIT_DIR:-$PWD}}
venv=${VENV:-$repo/.venv}
cmd=(srun --kill-on-bad-exit=1 --cpu-bind=none python -m alfsum_jax.main --jax_distributed "$@")
if [[ "${DRY_RUN:-0}" == 1 ]]; then
  printf '%q ' cd "$repo"; echo
  printf '%q ' "${cmd[@]}"; echo
  exit 0
fi
if [[ -z "${SLURM_JOB_ID:-}" ]]; then
  echo "not inside a SLURM job: submit this with sbatch (see the top of $0)" >&2
  exit 2
fi
cd "$repo"
# shellcheck disable=SC1091
. "$venv/bin/activate"
export HF_HUB_OFFLINE=${HF_HUB_OFFLINE:-1}   # a t5-base directory on the shared filesystem, not the hub
export XLA_PYTHON_CLIENT_MEM_FRACTION=${XLA_PYTHON_CLIENT_MEM_FRACTION:-0.9}
echo "job $SLURM_JOB_ID: ${SLURM_JOB_NUM_NODES:-1} node(s) x ${SLURM_NTASKS_PER_NODE:-?} task(s) on ${SLURM_JOB_NODELIST:-?}"
"${cmd[@]}"
