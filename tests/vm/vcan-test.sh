#!/usr/bin/env bash
# make vcan-test: run every test marked `socketcan` against vcan0/vcan1, then the backend
# benchmark. Where this kernel has AF_CAN and vcan0 + vcan1 exist, they run here directly;
# otherwise inside the throw-away VM (build.sh once, then boot.sh). Exit status = the tests'
# (3 when the VM cannot be built, with one line saying why).
set -uo pipefail
here=$(cd "$(dirname "$0")" && pwd)
repo=$(cd "$here/../.." && pwd)
cd "$repo" || exit 2
py="$repo/.venv/bin/python"
[ -x "$py" ] || { echo "vcan-test: no $py (run make setup)" >&2; exit 2; }
# one CPU for the tests: all their sends share one receive backlog, so frames stay in order
# (no -q here: pyproject's addopts has one, and a second hides pytest's "N passed, N skipped" line)
pin=$(command -v taskset >/dev/null && echo "taskset -c 0")
tests="AGRO_REQUIRE_SOCKETCAN=1 PYTHONDONTWRITEBYTECODE=1 $pin '$py' -m pytest -m socketcan -p no:cacheprovider --color=no -rs tests ${VCAN_PYTEST_ARGS:-}"
bench="'$py' tests/vm/bench_backends.py || echo 'vcan-test: benchmark failed (not a test failure)'"
body="t0=\$(date +%s%3N); $tests; rc=\$?; t1=\$(date +%s%3N); $bench; t2=\$(date +%s%3N)
echo \"vcan-test: in the VM/host: tests \$(( (t1 - t0) / 1000 )) s, benchmark \$(( (t2 - t1) / 1000 )) s\"
[ \$rc -eq 5 ] && echo 'vcan-test: no socketcan tests collected' && rc=1
exit \$rc"

native() {
    "$py" - <<'PY'
import socket, sys, os
try:
    socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
except (OSError, AttributeError):
    sys.exit(1)
sys.exit(0 if all(os.path.exists(f"/sys/class/net/{n}") for n in ("vcan0", "vcan1")) else 1)
PY
}

start=$(date +%s)
if native; then
    echo "vcan-test: this kernel has SocketCAN and vcan0/vcan1: running here, without the VM" >&2
    bash -c "$body"
    rc=$?
else
    "$here/build.sh"
    brc=$?
    [ "$brc" -eq 0 ] || { echo "vcan-test: SocketCAN was not tested (VM build failed, status $brc; CI: AGRO_SKIP_VCAN=1 skips it)" >&2; exit 3; }
    built=$(date +%s)
    "$here/boot.sh" "export AGRO_VCAN_EMULATED=1; $body"
    rc=$?
    echo "vcan-test: build/check $((built - start)) s, boot + run $(( $(date +%s) - built )) s" >&2
fi
echo "vcan-test: exit $rc, $(( $(date +%s) - start )) s wall" >&2
exit "$rc"
