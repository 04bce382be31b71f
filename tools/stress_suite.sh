#!/usr/bin/env bash
# Run the default test suite N times in a row while busy loops load every core, and report
# how many runs passed. The suite must not depend on an idle machine (issue 20, §3).
#
# usage: tools/stress_suite.sh [N] [pytest args...]     (default N = 20)
#   LOADERS=k   number of busy loops (default: the number of cores)
#   PYTHON=...  interpreter (default: .venv/bin/python of this checkout, else python3)
#   LOGS=dir    where each run's output goes, as run-<i>.txt (default: a new /tmp folder)
# The last line printed is
#   "stress: P of N runs passed (k busy loops on C cores)".
# Exit status: 0 if every run passed, 1 otherwise.
set -uo pipefail
cd "$(dirname "$0")/.."
n="${1:-20}"
shift || true
cores="$(nproc)"
loaders="${LOADERS:-$cores}"
python="${PYTHON:-}"
if [ -z "$python" ]; then
    if [ -x .venv/bin/python ]; then python=.venv/bin/python; else python=python3; fi
fi
logs="${LOGS:-$(mktemp -d /tmp/asvnav-stress.XXXXXX)}"
mkdir -p "$logs"
echo "stress: $n runs of the default suite, $loaders busy loops; logs in $logs"

pids=()
suite=""
stop_loaders() {
    for pid in "${pids[@]}"; do kill "$pid" 2>/dev/null; done
    wait "${pids[@]}" 2>/dev/null
    pids=()
}
# Stopping the loop stops the running suite at once, as Ctrl-C would: SIGINT to its process
# group, so that pytest tears its fixtures down (and the vessel and bridge processes of its
# test end with it, asvnav.lifeline); SIGTERM, then SIGKILL, if it has not ended in 60 s.
stop_suite() {
    [ -n "$suite" ] || return 0
    kill -INT -- "-$suite" 2>/dev/null
    for _ in $(seq 60); do kill -0 "$suite" 2>/dev/null || break; sleep 1; done
    kill -TERM -- "-$suite" 2>/dev/null && sleep 2
    kill -KILL -- "-$suite" 2>/dev/null
    wait "$suite" 2>/dev/null
}
trap stop_loaders EXIT
trap 'stop_suite; stop_loaders; exit 130' INT TERM
for _ in $(seq "$loaders"); do
    bash -c 'while :; do :; done' &
    pids+=("$!")
done

reset_sigint='import os, signal, sys
signal.signal(signal.SIGINT, signal.SIG_DFL)
os.execv(sys.executable, [sys.executable, "-m", "pytest", *sys.argv[1:]])'
passed=0
for i in $(seq "$n"); do
    start=$(date +%s)
    # in the background, so that a signal to this script is handled while the suite runs,
    # in a process group of its own (job control on: set -m), and with SIGINT handled:
    # a background job of a script (or anything under nohup) starts with SIGINT ignored,
    # and Python then never raises KeyboardInterrupt
    set -m
    "$python" -c "$reset_sigint" -q -p no:cacheprovider "$@" > "$logs/run-$i.txt" 2>&1 &
    suite=$!
    set +m
    wait "$suite"
    rc=$?
    suite=""
    if [ "$rc" -eq 0 ]; then
        passed=$((passed + 1))
        verdict=pass
    else
        verdict=FAIL
    fi
    summary="$(grep -E "[0-9]+ (passed|failed|errors?)" "$logs/run-$i.txt" | tail -n 1)"
    echo "run $i/$n: $verdict in $(( $(date +%s) - start )) s: $summary"
    grep -E "^(FAILED|ERROR) " "$logs/run-$i.txt" | sed 's/^/    /'
done
stop_loaders
echo "stress: $passed of $n runs passed ($loaders busy loops on $cores cores)"
[ "$passed" -eq "$n" ]
