#!/usr/bin/env bash
# N JAX processes on this machine (CPU, gloo collectives), data-parallel, one main command:
#
#   bash launch/cpu_multiprocess.sh 2 --config configs/t5.py:smoke,data_dir=data/synthetic --workdir runs/mp
#
# Everything after N goes to `python -m alfsum_jax.main` unchanged. Each process gets its own CPU
# device(s) (one, or XLA_FLAGS=--xla_force_host_platform_device_count=K for K each); together they
# form one mesh. Each process reads only its chunk of every global batch, so the run trains exactly
# as one process with N devices does. Process 0 writes metrics and checkpoints; its log is printed
# at the end (warnings dropped).
#
# Environment: PORT (coordinator port; default a free one), PYTHON (default: python on PATH),
# LOG_PREFIX (per-process logs LOG_PREFIX_<i>.log; default /tmp/alfsum_mp).
# Exit status: 0 if every process succeeded; otherwise the first failure's status, after the other
# processes are stopped (they would otherwise wait in a collective) and the failed log's tail shown.
set -euo pipefail
n=${1:?usage: cpu_multiprocess.sh NUM_PROCESSES MAIN_ARGS...}
shift
python=${PYTHON:-python}
log_prefix=${LOG_PREFIX:-/tmp/alfsum_mp}
port=${PORT:-$("$python" -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')}

declare -A process_of=()   # pid -> process id, for the processes still running
stop_running() {
  for pid in "${!process_of[@]}"; do kill "$pid" 2>/dev/null || true; done
}
trap stop_running EXIT
trap 'exit 130' INT TERM

for ((i = 0; i < n; i++)); do
  JAX_PLATFORMS=cpu "$python" -m alfsum_jax.main --jax_distributed --coordinator_address "127.0.0.1:$port" \
    --num_processes "$n" --process_id "$i" "$@" > "${log_prefix}_$i.log" 2>&1 &
  process_of[$!]=$i
done

rc=0
while ((${#process_of[@]} > 0)); do
  status=0
  wait -n -p finished "${!process_of[@]}" || status=$?
  i=${process_of[$finished]}
  unset "process_of[$finished]"
  if ((status != 0)); then
    echo "process $i failed (exit $status); stopping the others. The end of ${log_prefix}_$i.log:" >&2
    tail -n 40 "${log_prefix}_$i.log" >&2
    rc=$status
    break
  fi
done
stop_running
grep -v -i "warn" "${log_prefix}_0.log" || true
exit "$rc"
