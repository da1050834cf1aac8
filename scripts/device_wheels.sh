#!/usr/bin/env bash
# Download, once, on a machine with PyPI, the wheels the GPU image lacks
# (scripts/device_wheels.txt) into .whl/ at the repository root: Python 3.12, manylinux
# x86-64, binary only, no dependencies (the list names each one). .whl/ is git-ignored and
# travels to the GPU machine with the working tree (at most 64 MiB), where
# scripts/gpu_check.sh installs it offline.
#
#   bash scripts/device_wheels.sh            # then: bash scripts/gpu_check.sh (on the GPU machine)
#   PIP="python3 -m pip" bash scripts/device_wheels.sh
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
LIST="$ROOT/scripts/device_wheels.txt"
DEST="$ROOT/.whl"
LIMIT_MIB=64
if [[ -z "${PIP:-}" ]]; then
  if [[ -x "$ROOT/.venv/bin/python" ]]; then PIP="$ROOT/.venv/bin/python -m pip"; else PIP="python3 -m pip"; fi
fi
mkdir -p "$DEST"
# the requirements: every line's first word, comments and left-out notes skipped
mapfile -t REQS < <(sed -e 's/#.*//' -e 's/^[[:space:]]*//' -e 's/[[:space:]].*//' "$LIST" | grep -v '^$')
echo "downloading ${#REQS[@]} wheels into $DEST"
# ale-py and a few others ship manylinux_2_28 wheels only: several platform tags are accepted
$PIP download --only-binary=:all: --no-deps --python-version 3.12 --implementation cp --abi cp312 --abi abi3 --abi none \
  --platform manylinux2014_x86_64 --platform manylinux_2_17_x86_64 --platform manylinux_2_28_x86_64 \
  --platform any -d "$DEST" "${REQS[@]}"
# only the listed wheels stay (an older download of another version would travel too)
keep=$(mktemp)
for req in "${REQS[@]}"; do
  name="${req%%==*}"; version="${req#*==}"
  norm="$(echo "$name" | tr 'A-Z-.' 'a-z__')"
  ls "$DEST" | awk -v n="$norm" -v v="$version" 'BEGIN{IGNORECASE=1} { split($0, p, "-"); m=p[1]; gsub(/[-.]/, "_", m); if (tolower(m) == n && p[2] == v) print }' >> "$keep"
done
for f in "$DEST"/*.whl; do
  grep -qxF "$(basename "$f")" "$keep" || { echo "removing unlisted $(basename "$f")"; rm -f "$f"; }
done
rm -f "$keep"
bytes=$(du -cb "$DEST"/*.whl | tail -1 | cut -f1)
echo "$(ls "$DEST"/*.whl | wc -l) wheels, $((bytes / 1024 / 1024)) MiB ($bytes bytes) in $DEST"
if (( bytes > LIMIT_MIB * 1024 * 1024 )); then
  echo "error: .whl/ is over $LIMIT_MIB MiB: the device machine would not take it; shorten scripts/device_wheels.txt" >&2
  exit 1
fi
