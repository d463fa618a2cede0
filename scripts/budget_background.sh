#!/usr/bin/env bash
# The budget profile's cells still to train, in the background, one chain per core (the side
# studies are done; BUDGET_STAGES in a2pr_core/experiments/suites.py). Core 0 trains the main
# table's A2PR cells (locomotion, then maze-behind); core 1 the baselines' (the authors' IQL on
# mixed, maze-behind's TD3+BC, locomotion's TD3+BC and IQL), then helps with the A2PR cells: a
# cell that the other chain trains holds its lock and is skipped (runner.cell_lock), so no cell
# is trained twice and neither core idles while the other still has cells to start. Every call
# resumes: a cell already in results/ is skipped, one in progress continues from its last
# checkpoint.
#
#   scripts/budget_background.sh start [a2pr|baselines|short]  # a2pr and baselines (or one), at the lowest CPU priority
#   scripts/budget_background.sh stop [a2pr|baselines|short]   # SIGTERM: each cell in progress checkpoints where it is
#   scripts/budget_background.sh status              # what runs, and each suite's progress
#
# Stopping one chain frees its core (for a test run, say) while the other goes on.
#
# Logs: ~/.cache/a2pr/suite/{a2pr,baselines}.log. Finished cells are published under results/budget/
# and are committed with `a2pr suite commit --profile budget` (docs/results.md). `nice` alone
# does not lower a setsid job's share of its core while the kernel's autogroup scheduling is on
# (every setsid is a new group and CPU is shared between groups first), so each chain's group
# gets nice 19 too.
set -euo pipefail
cd "$(dirname "$0")/.."
LOGS="$HOME/.cache/a2pr/suite"
A2PR=.venv/bin/a2pr
RUN="$A2PR suite run --profile budget --jobs 1"
# name, core, then the chain's runs in order
chains=(
  "a2pr 0 locomotion:a2pr maze-behind:a2pr"
  "baselines 1 mixed:iql maze-behind:td3bc locomotion:td3bc,iql locomotion:a2pr maze-behind:a2pr"
  "short 0 locomotion:iql,td3bc maze-behind:td3bc"
)
# `start` alone starts these; `short` (core 0's alternative to `a2pr`: the baselines' cells,
# 10-20 min each, in the other order) is for a session too short for an A2PR cell (1.5-2 h).
default_chains="a2pr baselines"

chain_pid() {  # the chain's process group leader, if it is alive
  local pid
  pid=$(cat "$LOGS/$1.pid" 2>/dev/null || true)
  [ -n "$pid" ] && kill -0 "$pid" 2>/dev/null && echo "$pid"
  return 0
}

only="${2:-}"
case "$only" in ""|a2pr|baselines|short) ;; *) echo "$0: no chain named '$only' (a2pr, baselines, short)" >&2; exit 2 ;; esac

case "${1:-status}" in
  start)
    mkdir -p "$LOGS"
    for chain in "${chains[@]}"; do
      read -r name core steps <<< "$chain"
      [ -n "$only" ] && [ "$name" != "$only" ] && continue
      [ -z "$only" ] && [[ " $default_chains " != *" $name "* ]] && continue
      if [ -n "$(chain_pid "$name")" ]; then
        echo "$name: already running (pid $(chain_pid "$name"))"
        continue
      fi
      cmd=""
      for step in $steps; do
        cmd="${cmd:+$cmd && }$RUN ${step%%:*} --arms ${step#*:}"
      done
      OMP_NUM_THREADS=1 setsid nohup nice -n 19 taskset -c "$core" bash -c "$cmd" \
        >> "$LOGS/$name.log" 2>&1 < /dev/null &
      pid=$!
      echo "$pid" > "$LOGS/$name.pid"
      sleep 1
      [ -w /proc/$pid/autogroup ] && echo 19 > /proc/$pid/autogroup
      echo "$name: started on core $core (pid $pid, log $LOGS/$name.log): $cmd"
    done
    ;;
  stop)
    for chain in "${chains[@]}"; do
      read -r name _ _ <<< "$chain"
      [ -n "$only" ] && [ "$name" != "$only" ] && continue
      pid=$(chain_pid "$name")
      # the whole group: the chain's shell (no next run starts) and the run it waits on
      [ -n "$pid" ] && kill -TERM -- "-$pid" && echo "$name: asked chain $pid to checkpoint and stop"
    done
    ;;
  status)
    for chain in "${chains[@]}"; do
      read -r name core _ <<< "$chain"
      pid=$(chain_pid "$name")
      if [ -z "$pid" ]; then
        echo "$name (core $core): not running"
        continue
      fi
      now=$(pgrep -g "$pid" -af "python.* suite run" | sed -E 's/^([0-9]+) .*suite run (.*)$/pid \1: \2/' || true)
      echo "$name (core $core): chain $pid; ${now:-between runs}"
    done
    $A2PR suite plan --profile budget --results results | sed -n "/^progress in/,\$p"
    ;;
  *)
    echo "usage: $0 start|stop|status" >&2
    exit 2
    ;;
esac
