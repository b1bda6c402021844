#!/usr/bin/env bash
# N JAX processes on this machine (CPU, gloo collectives), data-parallel, one main command.
#   bash launch/cpu_multiprocess.sh 2 --config configs/t5.py:smoke,data_dir=data/synthetic --workdir runs/mp
# Each process reads only its slice of the data (process_index::process_count); process 0 writes
# metrics and prints. Exits non-zero if any process fails.
set -euo pipefail
n=${1:?usage: cpu_multiprocess.sh NUM_PROCESSES MAIN_ARGS...}
shift
port=${PORT:-$(python -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')}
pids=()
for ((i = 0; i < n; i++)); do
  JAX_PLATFORMS=cpu python -m alfsum_jax.main --jax_distributed --coordinator_address "127.0.0.1:$port" \
    --num_processes "$n" --process_id "$i" "$@" > "${LOG_PREFIX:-/tmp/alfsum_mp}_$i.log" 2>&1 &
  pids+=($!)
done
rc=0
for pid in "${pids[@]}"; do wait "$pid" || rc=$?; done
cat "${LOG_PREFIX:-/tmp/alfsum_mp}_0.log" | grep -v -i "warn" || true
exit "$rc"
