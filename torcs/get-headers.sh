#!/usr/bin/env bash
# Puts the TORCS 1.3.7 robot API headers (car.h, robot.h, track.h, raceman.h, robottools.h,
# tgf.h, osspec.h, tmath/*.h) into DEST (default /usr/local/include/torcs), from the Debian
# source package of the installed torcs. Debian ships no torcs headers package, and the
# machine's apt sources may hold no deb-src entry: this script adds none to /etc/apt. It builds
# a private apt configuration whose only entry is the deb-src twin of the archive that the torcs
# binary package comes from (as `apt-cache policy torcs` reports it), downloads the source with
# `apt-get source --download-only`, extracts only the headers and deletes the rest.
# Idempotent: does nothing when DEST already holds the headers.
#
# Copyright (C) 2026 the kerb authors
# SPDX-License-Identifier: GPL-2.0-or-later
set -euo pipefail

DEST="${1:-${TORCS_INCLUDE:-/usr/local/include/torcs}}"
QUIET="${QUIET:-0}"
say() { [ "$QUIET" = 1 ] || echo "get-headers: $*"; }

if [ -f "$DEST/car.h" ] && [ -f "$DEST/robottools.h" ] && [ -f "$DEST/tmath/linalg_t.h" ] \
   && [ -f "$DEST/osspec.h" ]; then
  say "headers already in $DEST"
  exit 0
fi

command -v apt-get >/dev/null || { echo "get-headers: apt-get not found (not Debian?)" >&2; exit 1; }
origin="$(apt-cache policy torcs 2>/dev/null | awk '$1 ~ /^[0-9]+$/ && $2 ~ /:\/\// {print $2, $3; exit}')"
if [ -z "$origin" ]; then
  echo "get-headers: apt knows no archive for the torcs package (run apt-get update first)" >&2
  exit 1
fi
uri="${origin%% *}"
suite_comp="${origin#* }"       # e.g. bookworm/main
suite="${suite_comp%%/*}"
comp="${suite_comp#*/}"

work="$(mktemp -d "${TMPDIR:-/tmp}/kerb-torcs-src.XXXXXX")"
trap 'rm -rf "$work"' EXIT
mkdir -p "$work/parts" "$work/lists/partial" "$work/src"
echo "deb-src $uri $suite $comp" > "$work/parts/torcs-src.list"
APT=(apt-get -q -o "Dir::Etc::SourceList=/dev/null" -o "Dir::Etc::SourceParts=$work/parts"
     -o "Dir::State::Lists=$work/lists" -o "APT::Sandbox::User=root")

say "source index from $uri $suite $comp"
timeout 600 "${APT[@]}" update >"$work/update.log" 2>&1 || { cat "$work/update.log" >&2; exit 1; }
say "downloading the torcs source package (about 400 MB)"
(cd "$work/src" && timeout 900 "${APT[@]}" source --download-only torcs >"$work/source.log" 2>&1) \
  || { cat "$work/source.log" >&2; exit 1; }
orig="$(ls "$work"/src/torcs_*.orig.tar.* 2>/dev/null | head -n 1)"
[ -n "$orig" ] || { echo "get-headers: no torcs orig tarball downloaded" >&2; cat "$work/source.log" >&2; exit 1; }

say "extracting the headers from $(basename "$orig")"
(cd "$work" && timeout 900 tar -xf "$orig" --wildcards --no-anchored \
   '*/src/interfaces/*.h' '*/src/libs/tgf/tgf.h' '*/src/libs/tgf/os.h' \
   '*/src/libs/robottools/robottools.h' '*/src/linux/osspec.h' '*/src/linux/linuxspec.h' \
   '*/src/libs/math/*.h' '*/COPYING')
top="$(ls -d "$work"/torcs-*/ | head -n 1)"
mkdir -p "$DEST/tmath"
cp "$top"/src/interfaces/*.h "$top"/src/libs/tgf/tgf.h "$top"/src/libs/tgf/os.h \
   "$top"/src/libs/robottools/robottools.h "$top"/src/linux/osspec.h "$top"/src/linux/linuxspec.h "$DEST/"
cp "$top"/src/libs/math/*.h "$DEST/tmath/"
[ -f "$top/COPYING" ] && cp "$top/COPYING" "$DEST/COPYING"
echo "TORCS $(basename "$orig") headers (GPL-2.0-or-later), from the Debian source package" > "$DEST/SOURCE"
say "headers in $DEST"
