#!/usr/bin/env bash
# One call of a time-limited GPU machine for `automate_scratch`: unpack the AutoMate pack if it
# was carried, start TASKS from scratch in the background (or find them still running from the
# call before), then report every 40 s until LIMIT seconds have passed or the run has ended, and
# copy its log and record to OUT. Run the same command again in the next call of the machine.
#
#   experiments/scratch-call.sh TASKS [automate_scratch flags ...]
#   env: OUT (runs/scratch-out) LIMIT (560) PACK (automate-pack) AP (runs/ap: where it unpacks)
#        SCRATCH_PY (python, else python3)
#        WORK (runs/scratch-TASKS: the run, its log and record)
set -u
tasks=${1:?usage: experiments/scratch-call.sh TASKS [automate_scratch flags ...]}
shift
started=$(date +%s)
root=$(realpath "$(dirname "$0")/..")
cd "$root" || exit 1
out=$(realpath -m "${OUT:-runs/scratch-out}")
python=${SCRATCH_PY:-$(command -v python || command -v python3)}
work=$(realpath -m "${WORK:-runs/scratch-${tasks//,/-}}")
mkdir -p "$work" "$out"
# shellcheck source=experiments/automate-pack.sh
. "$root/experiments/automate-pack.sh"
# The record lives under runs/: a call's fresh copy of the tree would replace one in results/.
[ -f "$work/scratch.json" ] || cp results/automate/scratch.json "$work/" 2>/dev/null
running() { [ -f "$work/pid" ] && kill -0 "$(cat "$work/pid")" 2>/dev/null; }
if ! running && [ ! -f "$work/done" ]; then
  # setsid: the run, and the marker written when it succeeds, outlive the call
  XLA_PYTHON_CLIENT_PREALLOCATE=false PYTHONUNBUFFERED=1 setsid nohup sh -c \
    'w=$1; shift; "$@" && touch "$w/done"' sh "$work" "$python" \
    -m srsa_jax.tools.automate_scratch --tasks "$tasks" --out "$work/run" \
    --results "$work/scratch" "$@" >>"$work/log" 2>&1 </dev/null &
  echo $! >"$work/pid"
fi
while [ $(($(date +%s) - started)) -lt $((${LIMIT:-560} - 45)) ]; do
  sleep 5
  running || break
  [ $((($(date +%s) - started) % 40)) -lt 5 ] && grep -v -i "warn" "$work/log" | tail -n 1
done
grep -v -i "warn" "$work/log" | tail -n 3
cp "$work/log" "$out/scratch-${tasks//,/-}.log"
[ -f "$work/done" ] && cp "$work"/scratch.json "$work"/scratch.md "$out"/
if running; then echo "scratch-call: still running; call again"; else
  [ -f "$work/done" ] && echo "scratch-call: done" || { echo "scratch-call: the run failed" >&2; exit 1; }
fi
