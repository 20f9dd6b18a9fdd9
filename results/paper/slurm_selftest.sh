#!/usr/bin/env bash
# A real single-node SLURM on this machine (munged, slurmctld and slurmd, a minimal slurm.conf in a folder
# of its own) runs a two-row array of tiny rows (Shoot alone, 2,000 master steps, seeds 1 and 2, 2 threads)
# through results/paper/slurm.sbatch to finished row folders; then report.py reads them. Every daemon is
# stopped at the end. Needs root and Debian's SLURM 22.05: apt-get install slurmctld slurmd slurm-client munge
#
#   bash results/paper/slurm_selftest.sh [WORK_DIR]      # from any folder; python: the one on PATH
set -euo pipefail
root=$(cd "$(dirname "$0")/../.." && pwd)
for tool in sbatch sinfo slurmctld slurmd munged; do
  command -v "$tool" > /dev/null || { echo "slurm_selftest.sh: $tool not found (apt-get install slurmctld slurmd slurm-client munge)" >&2; exit 2; }
done
[ "$(id -u)" -eq 0 ] || { echo "slurm_selftest.sh: needs root (it starts munged, slurmctld and slurmd)" >&2; exit 2; }
work=$(mkdir -p "${1:-$(mktemp -d /tmp/slurm-selftest.XXXX)}" && cd "${1:-$_}" && pwd)
mkdir -p "$work/state" "$work/spool" "$work/munge"
host=$(hostname -s)
pids=()
stop() { for pid in "${pids[@]}"; do kill "$pid" 2> /dev/null || true; done; }
trap stop EXIT
dd if=/dev/urandom of="$work/munge/munge.key" bs=1024 count=1 status=none
chmod 700 "$work/munge"; chmod 400 "$work/munge/munge.key"
munged --force --foreground --key-file="$work/munge/munge.key" --socket="$work/munge/munge.socket" \
  --pid-file="$work/munge/munged.pid" --log-file="$work/munge/munged.log" --seed-file="$work/munge/munged.seed" &
pids+=($!)
cat > "$work/slurm.conf" <<CONF
ClusterName=selftest
SlurmctldHost=$host
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
AuthInfo=socket=$work/munge/munge.socket
CredType=cred/munge
SlurmctldPort=6917
SlurmdPort=6918
StateSaveLocation=$work/state
SlurmdSpoolDir=$work/spool
SlurmctldPidFile=$work/slurmctld.pid
SlurmdPidFile=$work/slurmd.pid
SlurmctldLogFile=$work/slurmctld.log
SlurmdLogFile=$work/slurmd.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
SelectType=select/cons_tres
SelectTypeParameters=CR_CPU
MpiDefault=none
ReturnToService=2
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
NodeName=$host CPUs=$(nproc) State=UNKNOWN
PartitionName=selftest Nodes=ALL Default=YES MaxTime=INFINITE State=UP
CONF
export SLURM_CONF=$work/slurm.conf
for _ in $(seq 50); do [ -S "$work/munge/munge.socket" ] && break; sleep 0.1; done
slurmctld -D -f "$SLURM_CONF" & pids+=($!)
slurmd -D -f "$SLURM_CONF" & pids+=($!)
for _ in $(seq 60); do sinfo -h -o %T 2> /dev/null | grep -q idle && break; sleep 1; done
sinfo -h -o "%P %D %T %c" | sed 's/^/sinfo: /'
cd "$root"
export OUT=$work/rows GRID="s:none:2000:1,2" THREADS=2 EVALUATE=battle
bash experiments.sh --prepare                 # OUT made before the array, which logs into it
n=$(bash experiments.sh --list | wc -l)
echo "grid: $n rows"; bash experiments.sh --list | sed 's/^/  /'
sbatch --wait --array=0-$((n - 1)) --cpus-per-task=1 --time=10 --output="$OUT/slurm-%a.log" results/paper/slurm.sbatch
for k in $(seq 0 $((n - 1))); do echo "slurm-$k.log:"; sed 's/^/  /' "$OUT/slurm-$k.log"; done
finished=$(ls "$OUT"/*/row.txt 2> /dev/null | wc -l)
echo "finished rows: $finished of $n"
[ "$finished" -eq "$n" ] || { echo "slurm_selftest.sh: FAILED (see $work)" >&2; exit 1; }
python results/paper/report.py "$OUT" --target s | grep -E "^## |^s\+none " | head -8
echo "slurm_selftest.sh: passed ($work)"
