#!/usr/bin/env bash
# One call of a time-limited GPU machine for the NaN sweep (`make bench-nan`): unpack the
# AutoMate pack if it was carried, start the 217-task sweep in the background (or find it still
# running from the call before), then report every 40 s until LIMIT seconds have passed or the
# sweep has ended, and copy its log and record to OUT. Run the same command again in the next
# call of the machine; beside experiments/scratch-call.sh it shares the card and the pack.
#
#   experiments/nan-call.sh [nan_sweep flags ...]
#   env: OUT (runs/nan-out) LIMIT (560) PACK (automate-pack) AP (runs/ap: where it unpacks)
#        NAN_PY (python, else python3) WORK (runs/nan-sweep: the sweep's record and log)
set -u
started=$(date +%s)
root=$(realpath "$(dirname "$0")/..")
cd "$root" || exit 1
out=$(realpath -m "${OUT:-runs/nan-out}")
python=${NAN_PY:-$(command -v python || command -v python3)}
work=$(realpath -m "${WORK:-runs/nan-sweep}")
mkdir -p "$work" "$out"
# shellcheck source=experiments/automate-pack.sh
. "$root/experiments/automate-pack.sh"
# with the pack the sweep reads every AutoMate task from it; without, it builds them (coacd)
from=()
[ -n "${SRSA_CACHE-}" ] && from=(--automate-dir "$SRSA_AUTOMATE_DIR" --cache "$SRSA_CACHE" --cached-only)
# shellcheck source=experiments/detached.sh
. "$root/experiments/detached.sh"
detached_start "$work" "$python" -m srsa_jax.tools.nan_sweep --tasks all "${from[@]}" \
  --out "$work" "$@"
detached_report "$work" $((started + ${LIMIT:-560} - 30))
cp "$work/log" "$out/nan-sweep.log"
# the record is rewritten after each group: a partial one lets a later machine keep that group
cp "$work"/nan-sweep.json "$work"/nan-sweep.md "$out"/ 2>/dev/null
detached_status "$work" nan-call sweep
