#!/usr/bin/env bash
# Real-terminal check of the operator's TUI: runs `dronehold demo --headless`
# (simulated drone + daemon, no TUI of its own), then `dronehold tui` inside a
# detached tmux session (a real terminal of 100x30), types keys with
# `tmux send-keys` — Shift-Q take off, X hold, Shift-Y land — and reads the
# screen with `tmux capture-pane` after each step: telemetry must arrive, the
# flight state must change, HOLD must show, and the top-down trajectory must
# be drawn (start square and the drone's heading arrow).
#
# usage: tools/tui_tmux_check.sh [WAIT_SECONDS]   (prints the captured screens)
#   exit 0 pass; 1 the TUI failed; 3 the TUI worked but the simulated drone did not
#   take off / hold / land (the pipeline behind the API); 77 no tmux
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
SIM_PID=""
# The demo and the sim each run in their own process group (setsid), so their
# children (the daemon's stage processes, the simulator) stop with them.
stop_group() {
    local pid=$1 pgid
    pgid=$(ps -o pgid= -p "$pid" 2>/dev/null | tr -d ' ')
    [ -n "$pgid" ] || return 0
    kill -TERM -- "-$pgid" 2>/dev/null
    for _ in $(seq 100); do kill -0 -- "-$pgid" 2>/dev/null || return 0; sleep 0.1; done
    echo "(process group $pgid still running after 10 s: SIGKILL)"
    kill -KILL -- "-$pgid" 2>/dev/null
}
# Processes started for this check, found by their environment: every one of
# them inherited our private RUNTIME_DIRECTORY (the demo starts the sim and the
# daemon in sessions of their own, out of reach of its process group).
ours() {
    local f pid
    for f in /proc/[0-9]*/environ; do
        pid=${f#/proc/}; pid=${pid%/environ}
        { tr '\0' '\n' <"$f"; } 2>/dev/null | grep -qx "RUNTIME_DIRECTORY=$RUNTIME_DIRECTORY" && echo "$pid"
    done
}
stop_ours() {
    local pids
    pids=$(ours)
    [ -n "$pids" ] || return 0
    kill -TERM $pids 2>/dev/null
    for _ in $(seq 100); do pids=$(ours); [ -n "$pids" ] || return 0; sleep 0.1; done
    echo "(still running after 10 s, SIGKILL: $pids)"
    kill -KILL $pids 2>/dev/null
}
cleanup() {
    tmux kill-session -t "$SESSION" 2>/dev/null
    [ -n "$DEMO_PID" ] && stop_group "$DEMO_PID"
    [ -n "$SIM_PID" ] && stop_group "$SIM_PID"
    stop_ours
    rm -rf "$WORK"
}
trap cleanup EXIT

report() {
    echo "---- last screen ----"; tmux capture-pane -p -t "$SESSION" 2>/dev/null
    echo "---- TUI log (tail) ----"; tail -n 15 "$WORK/tui.log" 2>/dev/null
    echo "---- demo/daemon log (tail) ----"; tail -n 30 "$WORK/demo.log" 2>/dev/null
}
# fail: the TUI itself misbehaved (exit 1) — unless the daemon is gone by then,
# which is the pipeline's failure (exit 3)
fail() {
    if ! kill -0 "$DEMO_PID" 2>/dev/null || ! "$PY" -m dronehold status --timeout 1 >/dev/null 2>&1; then
        fail_flight "$* — the demo/daemon stopped answering"
    fi
    echo "FAIL: $*"; report; exit 1
}
# fail_flight: the TUI showed telemetry and got its requests answered, but the
# simulated drone did not do what was asked — the pipeline behind the API (exit 3)
fail_flight() { echo "FAIL (drone, not TUI): $*"; report; exit 3; }

# wait_screen PATTERN SECONDS: until the TUI's screen matches the extended regex
wait_screen() {
    local deadline=$((SECONDS + $2))
    while [ $SECONDS -lt $deadline ]; do
        if tmux capture-pane -p -t "$SESSION" 2>/dev/null | grep -Eq "$1"; then return 0; fi
        sleep 0.25
    done
    return 1
}

# ack ACTION: the TUI's session log (--log) shows the daemon's answer to ACTION
# (the log pane on screen may already have scrolled on). "ACTION...: ok" passes;
# a refusal or timeout means the TUI did its job and the daemon did not (exit 3);
# no line at all is the TUI's fault (exit 1).
ack() {
    local deadline=$((SECONDS + 10)) line
    while [ $SECONDS -lt $deadline ]; do
        if grep -Eq " tui: $1( [^:]*)?: ok$" "$WORK/tui.log" 2>/dev/null; then return 0; fi
        line=$(grep -E " (tui|daemon): $1( [^:]*)?( refused)?: " "$WORK/tui.log" 2>/dev/null | grep -v ": ok$" | tail -n 1)
        if [ -n "$line" ]; then fail_flight "$1 not accepted: ${line#* * }"; fi
        sleep 0.25
    done
    fail "no answer to $1 in the TUI's log"
}

command -v tmux >/dev/null || { echo "SKIP: tmux not installed"; exit 77; }

# free ports for the simulated drone, so this never collides with another sim
read -r AT NAV VID CTL < <("$PY" - <<'PYEOF'
import socket
kinds = (socket.SOCK_DGRAM, socket.SOCK_DGRAM, socket.SOCK_STREAM, socket.SOCK_STREAM)
socks = [socket.socket(socket.AF_INET, kind) for kind in kinds]
for s in socks:
    s.bind(("127.0.0.1", 0))
print(*[s.getsockname()[1] for s in socks])
PYEOF
)
CONFIG="$WORK/check.toml"
printf '[drone]\nat_port = %s\nnavdata_port = %s\nvideo_port = %s\ncontrol_port = %s\n' \
    "$AT" "$NAV" "$VID" "$CTL" >"$CONFIG"
export DRONEHOLD_CONFIG="$CONFIG"
echo "drone ports: AT $AT, navdata $NAV, video $VID, config $CTL; runtime dir $RUNTIME_DIRECTORY"

if [ "${DRONEHOLD_TUI_CHECK_PARTS:-0}" = "1" ]; then
    # without the demo: `dronehold sim` + `dronehold daemon` pointed at it
    echo "starting: dronehold sim + dronehold daemon ${DRONEHOLD_TUI_CHECK_DAEMON_ARGS:-}"
    setsid "$PY" -m dronehold sim --config "$CONFIG" --seed 1 >"$WORK/sim.log" 2>&1 &
    SIM_PID=$!
    sleep 1
    setsid "$PY" -m dronehold daemon --config "$CONFIG" ${DRONEHOLD_TUI_CHECK_DAEMON_ARGS:-} >"$WORK/demo.log" 2>&1 &
    DEMO_PID=$!
else
    echo "starting: dronehold demo --headless"
    setsid "$PY" -m dronehold demo --headless --config "$CONFIG" --runtime-dir "$RUNTIME_DIRECTORY" \
        >"$WORK/demo.log" 2>&1 &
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
    "RUNTIME_DIRECTORY='$RUNTIME_DIRECTORY' DRONEHOLD_CONFIG='$CONFIG' '$PY' -m dronehold tui --no-interactive --log '$WORK/tui.log'; echo TUI EXITED \$?; sleep 30" \
    || fail "cannot start tmux"

wait_screen "drone ok|DRONE LINK LOST" 20 || fail "no telemetry reached the TUI"
echo "telemetry on screen"

tmux send-keys -t "$SESSION" -l "Q"                       # Shift-Q: take off
ack takeoff
wait_screen " (flying|hovering|taking_off) " "$WAIT" || fail_flight "the drone did not take off"
echo "==== after Shift-Q (take off) ===="; tmux capture-pane -p -t "$SESSION"

sleep 3                                                    # let it climb
tmux send-keys -t "$SESSION" -l "x"                       # X: HOLD
ack hold
wait_screen " HOLD " 10 || fail_flight "the controller did not enter HOLD"
sleep 3
SCREEN=$(tmux capture-pane -p -t "$SESSION")
echo "==== after X (HOLD) ===="; echo "$SCREEN"
echo "$SCREEN" | grep -q "□" || fail "no start square in the trajectory"
echo "$SCREEN" | grep -Eq "[↑↗→↘↓↙←↖]" || fail_flight "no position estimate: no drone in the trajectory"

tmux send-keys -t "$SESSION" -l "Y"                       # Shift-Y: land
ack land
wait_screen " landed " "$WAIT" || fail_flight "the drone did not land"
echo "==== after Shift-Y (land) ===="; tmux capture-pane -p -t "$SESSION"

tmux send-keys -t "$SESSION" Escape                        # Esc: quit the TUI (textual draws on stderr:
wait_screen "TUI EXITED 0" 10 || fail "the TUI did not quit cleanly on Esc"   # a traceback would show here)
echo "PASS: took off, held and landed the simulated drone from the TUI in a real terminal"
exit 0
