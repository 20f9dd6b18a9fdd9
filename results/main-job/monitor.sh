#!/bin/bash
# every 60 s: UTC time, trainer rss (MB), engines' total rss (MB), engine count, checkpoint mtime, MemAvailable (MB)
RUN=$1; OUT=$2
while true; do
  pid=$(ps -eo pid=,args= | grep -F "msc_a3c.py" | grep -F "$RUN" | grep -v -e grep -e "--eval" | awk "{print \$1}" | head -1)
  [ -z "$pid" ] && { echo "$(date -u +%FT%TZ) no trainer" >> $OUT; sleep 60; continue; }
  trss=$(awk '/VmRSS/{print int($2/1024)}' /proc/$pid/status 2>/dev/null)
  erss=$(ps -C vizdoom -o rss= | awk '{s+=$1} END{print int(s/1024)}')
  n=$(ps -C vizdoom -o pid= | wc -l)
  ck=$(stat -c %Y results/main-job/$RUN/checkpoint.pt 2>/dev/null || echo -)
  avail=$(awk '/MemAvailable/{print int($2/1024)}' /proc/meminfo)
  echo "$(date -u +%FT%TZ) trainer_rss=$trss engines_rss=$erss engines=$n checkpoint_mtime=$ck avail=$avail" >> $OUT
  sleep 60
done
