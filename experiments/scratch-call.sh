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
# shellcheck source=experiments/detached.sh
. "$root/experiments/detached.sh"
detached_start "$work" "$python" -m srsa_jax.tools.automate_scratch --tasks "$tasks" \
  --out "$work/run" --results "$work/scratch" "$@"
detached_report "$work" $((started + ${LIMIT:-560} - 45))
cp "$work/log" "$out/scratch-${tasks//,/-}.log"
[ -f "$work/done" ] && cp "$work"/scratch.json "$work"/scratch.md "$out"/
detached_status "$work" scratch-call run
