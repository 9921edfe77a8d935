#!/usr/bin/env bash
# The suite's stability check: CI from a fresh clone N times in a row (default 5), each in
# its own random order (make test picks a seed and prints it) and in parallel, stopping at
# the first failure; with BUSY=1 (the default) beside a CPU-heavy process (one busy-loop
# Python process taking a core), with BUSY=0 on a quiet machine. Each run clones this
# repository's HEAD as it is when the run starts. One line per run in $OUT/summary
# (commit, exit code, seconds, the seed, pytest's last lines); the full output of run i
# in $OUT/run<i>.log.
#   tools/ci_repeat.sh [N] [OUT]      e.g. BUSY=0 tools/ci_repeat.sh 5 /tmp/ci-repeat
set -uo pipefail
runs=${1:-5}
out=${2:-/tmp/ci-repeat}
repo=$(cd "$(dirname "$0")/.." && pwd)
mkdir -p "$out"
if [ "${BUSY:-1}" = 1 ]; then
    python3 -c 'while True: pass' &
    hog=$!
    trap 'kill $hog 2>/dev/null' EXIT
fi
for i in $(seq 1 "$runs"); do
    clone=$(mktemp -d /tmp/ci-repeat-clone.XXXX)
    git clone -q "$repo" "$clone"
    commit=$(git -C "$clone" rev-parse --short HEAD)
    start=$(date +%s)
    (cd "$clone" && .ci/run) > "$out/run$i.log" 2>&1
    status=$?
    seed=$(grep -o 'random order seed [0-9]*' "$out/run$i.log" | head -1)
    last=$(grep -E '(passed|failed).* in [0-9.]+s' "$out/run$i.log" | tr '\n' ' ')
    echo "run $i commit $commit exit $status seconds $(( $(date +%s) - start )) load $(cut -d' ' -f1-3 /proc/loadavg) $seed :: $last" \
        | tee -a "$out/summary"
    rm -rf "$clone"
    [ "$status" -eq 0 ] || exit "$status"
done
