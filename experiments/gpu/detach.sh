#!/bin/bash
# Run a long GPU job across several device calls: the job runs detached (its own process
# session, so it outlives the call that started it, for as long as the machine stays warm), and
# each later call waits on it and brings back what it has written so far.
#   bash experiments/gpu/detach.sh start NAME CMD...   start CMD (OUT=/tmp/jobs/NAME/out for it); returns at once
#   bash experiments/gpu/detach.sh wait NAME SECONDS [GLOB...]
#       wait until the job ends or SECONDS pass; print its log's tail; copy the files of its OUT
#       that match each GLOB into the call's $OUT (at most 8 files come back from a call)
#   bash experiments/gpu/detach.sh stop NAME           SIGINT to the job's process group (it checkpoints)
# A call's $OUT is emptied before each call, so the job never writes there itself.
set -u
verb=${1:?start|wait|stop}; name=${2:?job name}; shift 2
job=/tmp/jobs/$name
case "$verb" in
start)
  mkdir -p "$job/out"
  if [ -f "$job/pid" ] && kill -0 "$(cat "$job/pid")" 2>/dev/null; then
    echo "job $name is already running (pid $(cat "$job/pid"))"; exit 1
  fi
  rm -f "$job/rc"
  # setsid: a new session, so the device call's end does not kill it; rc written when it ends
  OUT="$job/out" setsid bash -c '"$@"; echo $? > "'"$job"'/rc"' job "$@" > "$job/log" 2>&1 < /dev/null &
  echo $! > "$job/pid"
  echo "started $name (pid $!): $*"
  ;;
wait)
  secs=${1:?seconds}; shift
  t_end=$(( $(date +%s) + secs ))
  while [ ! -f "$job/rc" ] && [ "$(date +%s)" -lt "$t_end" ]; do sleep 5; done
  if [ -f "$job/rc" ]; then echo "job $name ended: rc=$(cat "$job/rc")"; else echo "job $name still running"; fi
  tail -n 40 "$job/log"
  n=0
  for g in "$@"; do
    for f in "$job"/out/$g; do
      [ -f "$f" ] || continue
      if [ "$n" -ge 8 ]; then echo "not copied (8 files already): $f"; continue; fi
      cp "$f" "${OUT:?}/" && n=$((n + 1)) && echo "copied $(basename "$f") ($(du -h "$f" | cut -f1))"
    done
  done
  ;;
stop)
  [ -f "$job/pid" ] && kill -INT -- "-$(cat "$job/pid")" 2>/dev/null && echo "SIGINT sent to job $name"
  ;;
*) echo "unknown verb $verb"; exit 2 ;;
esac
