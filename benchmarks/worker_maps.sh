#!/usr/bin/env bash
# The memory maps (lines of /proc/PID/maps) and RSS of every python3 process, every 5 s, while a
# command runs: how close each pytest-xdist worker comes to vm.max_map_count (docs/performance.md).
#   bash benchmarks/worker_maps.sh python3 -m pytest -q        # log: ${LOG:-worker_maps.log}
set -u
log=${LOG:-worker_maps.log}
echo "# vm.max_map_count $(cat /proc/sys/vm/max_map_count); time pid maps rss_kb" > "$log"
(
  while true; do
    for p in $(pgrep python3); do
      n=$(wc -l < "/proc/$p/maps" 2>/dev/null) || continue
      echo "$(date +%T) $p $n $(awk '/VmRSS/{print $2}' "/proc/$p/status" 2>/dev/null)"
    done >> "$log"
    sleep 5
  done
) &
watcher=$!
"$@"
rc=$?
kill "$watcher"
echo "# largest per process (pid maps):" >> "$log"
awk '!/^#/ && $3 > m[$2] {m[$2] = $3} END {for (p in m) print "# " p, m[p]}' "$log" | sort -k3 -n | tail -4 >> "$log"
exit $rc
