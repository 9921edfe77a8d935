#!/usr/bin/env bash
# Build control_worker/_kernels.c with AddressSanitizer and UndefinedBehaviorSanitizer,
# run the tests that drive it, then put the normal build back. For changes to the C.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=.venv/bin/python
built=$($PY -c "import control_worker._kernels as k; print(k.__file__)")
include=$($PY -c "import sysconfig; print(sysconfig.get_paths()['include'])")
backup=$(mktemp)
cp "$built" "$backup"
trap 'cp "$backup" "$built"; rm -f "$backup"' EXIT
gcc -shared -fPIC -O1 -g -fno-omit-frame-pointer -fsanitize=address,undefined -ffp-contract=off \
    -I"$include" control_worker/_kernels.c -o "$built"
LD_PRELOAD="$(gcc -print-file-name=libasan.so):$(gcc -print-file-name=libubsan.so)" \
ASAN_OPTIONS=detect_leaks=0 UBSAN_OPTIONS=print_stacktrace=1:halt_on_error=1 \
    $PY -m pytest -q -p no:cacheprovider tests/control_worker/test_compiled_kernels.py \
        tests/control_worker/test_kinematics.py tests/control_worker/test_ramp_hold.py
