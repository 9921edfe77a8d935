#!/usr/bin/env bash
# The suite's stability check: CI from a fresh clone N times in a row (default 5) while a
# CPU-heavy process runs (one busy-loop Python process taking a core), stopping at the
# first failure. Each run clones this repository's HEAD as it is when the run starts.
# One line per run in $OUT/summary (commit, exit code, seconds, pytest's last line);
# the full output of run i in $OUT/run<i>.log.
#   tools/ci_repeat.sh [N] [OUT]      e.g. tools/ci_repeat.sh 5 /tmp/ci-repeat
set -uo pipefail
runs=${1:-5}
out=${2:-/tmp/ci-repeat}
repo=$(cd "$(dirname "$0")/.." && pwd)
mkdir -p "$out"
python3 -c 'while True: pass' &
hog=$!
trap 'kill $hog 2>/dev/null' EXIT
for i in $(seq 1 "$runs"); do
    clone=$(mktemp -d /tmp/ci-repeat-clone.XXXX)
    git clone -q "$repo" "$clone"
    commit=$(git -C "$clone" rev-parse --short HEAD)
    start=$(date +%s)
    (cd "$clone" && .ci/run) > "$out/run$i.log" 2>&1
    status=$?
    last=$(grep -E '(passed|failed)' "$out/run$i.log" | tail -1)
    echo "run $i commit $commit exit $status seconds $(( $(date +%s) - start )) load $(cut -d' ' -f1-3 /proc/loadavg) :: $last" \
        | tee -a "$out/summary"
    rm -rf "$clone"
    [ "$status" -eq 0 ] || exit "$status"
done
