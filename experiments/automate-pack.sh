# Sourced by the GPU call scripts, from the repository root: unpack the carried AutoMate pack
# (PACK, default automate-pack: automate.tar.xz and pieces.tar.xz of `make bench-nan-pack`) once
# into AP (runs/ap), under a lock so that two scripts started together unpack it once, then
# point SRSA_AUTOMATE_DIR and SRSA_CACHE at it.
pack=${PACK:-automate-pack}
ap=$(realpath -m "${AP:-runs/ap}")
if [ -f "$pack/automate.tar.xz" ]; then
  mkdir -p "$ap"
  (
    flock 9
    if [ ! -f "$ap/unpacked" ]; then
      mkdir -p "$ap/automate" "$ap/cache"
      tar -xJf "$pack/automate.tar.xz" -C "$ap/automate" &&
        tar -xJf "$pack/pieces.tar.xz" -C "$ap/cache" && touch "$ap/unpacked"
    fi
  ) 9>"$ap/lock" || { echo "$0: could not unpack $pack into $ap" >&2; exit 1; }
fi
if [ -f "$ap/unpacked" ]; then
  export SRSA_AUTOMATE_DIR=$ap/automate SRSA_CACHE=$ap/cache
fi
