#!/usr/bin/env bash
# One call of a time-limited GPU machine in the staged study: start STAGES in the background
# (or find them still running from the call before), beside them LANE stages if given (they
# wait for AFTER's marker where they read it), then every WAIT seconds write the hand-off and
# the logs next to EXPORT, until LIMIT seconds have passed or every lane has ended. Run the
# same command again in the next call of the same machine; a lane that was cut off resumes.
#
#   experiments/study-call.sh WORK STAGES [LANE_STAGES]
#   env: PRESET (procedural) SET ("KEY=VALUE ...") LIMIT (560) WAIT (120) AFTER (matrix)
#        EXPORT (WORK/handoff.tar.xz) PARTS (study-export's) STUDY_PY (python, else python3)
#        STUDY_OUT (WORK/results)
set -u
work=$(realpath -m "${1:?usage: experiments/study-call.sh WORK STAGES [LANE_STAGES]}")
stages=${2:?usage: experiments/study-call.sh WORK STAGES [LANE_STAGES]}
lane=${3:-}
started=$(date +%s)
limit=${LIMIT:-560}
export_to=$(realpath -m "${EXPORT:-$work/handoff.tar.xz}")
python=${STUDY_PY:-$(command -v python || command -v python3)}
common=(-s -C "$(dirname "$0")/.." PRESET="${PRESET:-procedural}" WORK="$work"
  STUDY_OUT="$(realpath -m "${STUDY_OUT:-$work/results}")" STUDY_PY="$python" SET="${SET:-}")
mkdir -p "$work" "$(dirname "$export_to")"
make "${common[@]}" study-start STAGE="$stages" || exit 1
if [ -n "$lane" ]; then
  XLA_PYTHON_CLIENT_PREALLOCATE=false make "${common[@]}" study-start LANE=lane \
    AFTER="${AFTER:-matrix}" STAGE="$lane" || exit 1
fi
while :; do
  left=$((limit - ($(date +%s) - started)))
  [ "$left" -lt 40 ] && break
  wait_s=$((left - 35))
  [ "$wait_s" -gt "${WAIT:-120}" ] && wait_s=${WAIT:-120}
  make "${common[@]}" study-wait WAIT="$wait_s" | tail -n 8
  command -v nvidia-smi >/dev/null && nvidia-smi --query-gpu=memory.used,utilization.gpu \
    --format=csv,noheader
  make "${common[@]}" study-export EXPORT="$export_to" ${PARTS:+PARTS="$PARTS"} >/dev/null ||
    echo "study-call: the hand-off was not written" >&2
  cp "$work"/study*.log "$(dirname "$export_to")"/ 2>/dev/null
  running=0
  for pid in "$work"/study*.pid; do kill -0 "$(cat "$pid")" 2>/dev/null && running=1; done
  [ "$running" = 0 ] && { echo "study-call: every lane has ended"; break; }
done
ls "$work/stages" 2>/dev/null
