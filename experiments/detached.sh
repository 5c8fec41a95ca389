# Sourced by the GPU call scripts: a job in its WORK folder that outlives the call that started
# it (setsid), so the next call of the same machine finds it running or finished.
#   detached_start WORK CMD...     CMD once (not while it runs, not after it succeeded), its
#                                  output appended to WORK/log; WORK/done marks its success
#   detached_running WORK          whether it runs now
#   detached_report WORK STOP_AT   every 40 s the log's last line, until STOP_AT (epoch seconds)
#                                  or the job's end; then its last 3 lines
#   detached_status WORK NAME WHAT "NAME: still running; call again", "NAME: done", or
#                                  "NAME: the WHAT failed" on stderr and status 1
detached_running() { [ -f "$1/pid" ] && kill -0 "$(cat "$1/pid")" 2>/dev/null; }

detached_start() {
  local work=$1
  shift
  detached_running "$work" || [ -f "$work/done" ] && return 0
  # setsid: the job, and the marker written when it succeeds, outlive the call
  XLA_PYTHON_CLIENT_PREALLOCATE=false PYTHONUNBUFFERED=1 setsid nohup sh -c \
    'w=$1; shift; "$@" && touch "$w/done"' sh "$work" "$@" >>"$work/log" 2>&1 </dev/null &
  echo $! >"$work/pid"
}

detached_report() {
  local work=$1 stop_at=$2 started
  started=$(date +%s)
  while [ "$(date +%s)" -lt "$stop_at" ]; do
    sleep 5
    detached_running "$work" || break
    [ $((($(date +%s) - started) % 40)) -lt 5 ] && grep -v -i "warn" "$work/log" | tail -n 1
  done
  grep -v -i "warn" "$work/log" | tail -n 3
}

detached_status() {
  if detached_running "$1"; then echo "$2: still running; call again"; else
    [ -f "$1/done" ] && echo "$2: done" || { echo "$2: the $3 failed" >&2; return 1; }
  fi
}
