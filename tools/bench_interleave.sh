#!/usr/bin/env bash
# Missed deadlines of the daemon against the bare loop, interleaved so that both see the same
# drift of this machine's noise: ROUNDS x (stewartd idle in STANDBY for S s on the realtime
# clock, then tools/bench_bare_loop.py for S s with 100 us of work a cycle beside cyclictest).
#   ./tools/bench_interleave.sh [ROUNDS=3] [S=30]
source "$(dirname "$0")/_venv.sh"
ROUNDS="${1:-3}"
S="${2:-30}"
WORK="$(mktemp -d)"
trap 'kill "$PID" 2>/dev/null; rm -rf "$WORK"' EXIT
for r in $(seq "$ROUNDS"); do
    stewartd --config config/prototype.toml --socket "$WORK/s.sock" --clock realtime 2>"$WORK/log" &
    PID=$!
    stewartctl --socket "$WORK/s.sock" wait STANDBY --timeout 120 >/dev/null
    sleep 1
    stewartctl --socket "$WORK/s.sock" stats --reset >/dev/null
    sleep "$S"
    echo "round $r daemon, STANDBY, $S s: $(stewartctl --socket "$WORK/s.sock" stats | head -1)"
    kill -TERM "$PID"
    wait "$PID"
    echo "round $r bare loop, 100 us busy, $S s: $(python tools/bench_bare_loop.py --duration "$S" --busy-us 100 | sed -n 2p)"
done
