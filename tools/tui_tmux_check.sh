#!/usr/bin/env bash
# Real-terminal check of the operator's TUI: runs `dronehold demo --headless`
# (simulated drone + daemon, no TUI of its own), then `dronehold tui` inside a
# detached tmux session (a real terminal of 100x30), types keys with
# `tmux send-keys` — Shift-Q take off, X hold, Shift-Y land — and reads the
# screen with `tmux capture-pane` after each step: telemetry must arrive, the
# flight state must change, HOLD must show, and the top-down trajectory must
# be drawn (start square and the drone's heading arrow).
#
# usage: tools/tui_tmux_check.sh [WAIT_SECONDS]   (exit 0 = pass; prints the captured screens)
#        DRONEHOLD_TUI_CHECK_PARTS=1 tools/tui_tmux_check.sh   (no demo: `dronehold sim` on free
#        ports + `dronehold daemon`; DRONEHOLD_TUI_CHECK_DAEMON_ARGS adds daemon options, e.g.
#        "--stages link,ekf,controller,api")
# Everything runs in a private runtime directory, so it does not touch a daemon
# you may have running. Needs tmux. tests/test_tui_tmux.py runs it when tmux and
# the demo exist.
set -u
WAIT=${1:-40}
PY=${PYTHON:-python3}
REPO=$(cd "$(dirname "$0")/.." && pwd)
WORK=$(mktemp -d /tmp/dronehold-tui-check.XXXXXX)
SESSION="dronehold-tui-check-$$"
export RUNTIME_DIRECTORY="$WORK/run"
mkdir -p "$RUNTIME_DIRECTORY"
chmod 700 "$RUNTIME_DIRECTORY"
cd "$REPO" || exit 2

DEMO_PID=""
cleanup() {
    tmux kill-session -t "$SESSION" 2>/dev/null
    if [ -n "$DEMO_PID" ] && kill -0 "$DEMO_PID" 2>/dev/null; then
        kill -TERM "$DEMO_PID" 2>/dev/null
        for _ in $(seq 50); do kill -0 "$DEMO_PID" 2>/dev/null || break; sleep 0.1; done
        kill -KILL "$DEMO_PID" 2>/dev/null
    fi
    if [ -n "$SIM_PID" ]; then kill -TERM "$SIM_PID" 2>/dev/null; sleep 0.5; kill -KILL "$SIM_PID" 2>/dev/null; fi
    rm -rf "$WORK"
}
trap cleanup EXIT

fail() {
    echo "FAIL: $*"
    echo "---- last screen ----"; tmux capture-pane -p -t "$SESSION" 2>/dev/null
    echo "---- demo/daemon log (tail) ----"; tail -n 30 "$WORK/demo.log" 2>/dev/null
    exit 1
}

# wait_screen PATTERN SECONDS: until the TUI's screen matches the extended regex
wait_screen() {
    local deadline=$((SECONDS + $2))
    while [ $SECONDS -lt $deadline ]; do
        if tmux capture-pane -p -t "$SESSION" 2>/dev/null | grep -Eq "$1"; then return 0; fi
        sleep 0.25
    done
    return 1
}

command -v tmux >/dev/null || { echo "SKIP: tmux not installed"; exit 77; }

SIM_PID=""
if [ "${DRONEHOLD_TUI_CHECK_PARTS:-0}" = "1" ]; then
    # without the demo: `dronehold sim` on free ports + `dronehold daemon` pointed at it
    read -r AT NAV VID CTL < <("$PY" - <<'PYEOF'
import socket
socks = [socket.socket(socket.AF_INET, kind) for kind in (socket.SOCK_DGRAM, socket.SOCK_DGRAM, socket.SOCK_STREAM, socket.SOCK_STREAM)]
for s in socks:
    s.bind(("127.0.0.1", 0))
print(*[s.getsockname()[1] for s in socks])
PYEOF
)
    echo "starting: dronehold sim (AT $AT, navdata $NAV, video $VID, config $CTL) + dronehold daemon"
    "$PY" -m dronehold sim --at-port "$AT" --navdata-port "$NAV" --video-port "$VID" --control-port "$CTL" \
        --seed 1 >"$WORK/sim.log" 2>&1 &
    SIM_PID=$!
    sleep 1
    "$PY" -m dronehold daemon --set drone.at_port="$AT" --set drone.navdata_port="$NAV" \
        --set drone.video_port="$VID" --set drone.control_port="$CTL" ${DRONEHOLD_TUI_CHECK_DAEMON_ARGS:-} \
        >"$WORK/demo.log" 2>&1 &
    DEMO_PID=$!
else
    echo "starting: dronehold demo --headless (runtime dir $RUNTIME_DIRECTORY)"
    "$PY" -m dronehold demo --headless >"$WORK/demo.log" 2>&1 &
    DEMO_PID=$!
fi

deadline=$((SECONDS + WAIT))
until "$PY" -m dronehold status --timeout 0.5 >/dev/null 2>&1; do
    kill -0 "$DEMO_PID" 2>/dev/null || fail "the demo exited early"
    [ $SECONDS -lt $deadline ] || fail "the daemon did not answer 'status' within ${WAIT} s"
    sleep 0.5
done
echo "daemon answers"

tmux new-session -d -s "$SESSION" -x 100 -y 30 \
    "RUNTIME_DIRECTORY='$RUNTIME_DIRECTORY' '$PY' -m dronehold tui --no-interactive; echo TUI EXITED \$?; sleep 30" \
    || fail "cannot start tmux"

wait_screen "drone ok|DRONE LINK LOST" 20 || fail "no telemetry reached the TUI"
echo "telemetry on screen"

tmux send-keys -t "$SESSION" -l "Q"                       # Shift-Q: take off
wait_screen "takeoff: ok" 10 || fail "takeoff request not acknowledged"
wait_screen " (flying|hovering|takingoff|taking_off|taking off) " "$WAIT" || fail "the drone did not take off"
echo "==== after Shift-Q (take off) ===="; tmux capture-pane -p -t "$SESSION"

sleep 3                                                    # let it climb
tmux send-keys -t "$SESSION" -l "x"                       # X: HOLD
wait_screen "hold on=True: ok|hold refused" 10 || fail "hold request not answered"
wait_screen " HOLD " 10 || fail "HOLD mode not shown"
sleep 3
SCREEN=$(tmux capture-pane -p -t "$SESSION")
echo "==== after X (HOLD) ===="; echo "$SCREEN"
echo "$SCREEN" | grep -q "□" || fail "no start square in the trajectory"
echo "$SCREEN" | grep -Eq "[↑↗→↘↓↙←↖]" || fail "no drone heading arrow in the trajectory"

tmux send-keys -t "$SESSION" -l "Y"                       # Shift-Y: land
wait_screen "land: ok" 10 || fail "land request not acknowledged"
wait_screen " landed " "$WAIT" || fail "the drone did not land"
echo "==== after Shift-Y (land) ===="; tmux capture-pane -p -t "$SESSION"

tmux send-keys -t "$SESSION" Escape                        # Esc: quit the TUI (textual draws on stderr:
wait_screen "TUI EXITED 0" 10 || fail "the TUI did not quit cleanly on Esc"   # a traceback would show here)
echo "PASS: took off, held and landed the simulated drone from the TUI in a real terminal"
exit 0
