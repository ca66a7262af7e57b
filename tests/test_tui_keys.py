"""The shared key map: every key of the reference thesis (Škoda 2014) sends the right API request with the
Command sign conventions, and textual / raw-terminal key input maps to it."""

from __future__ import annotations

import pytest

from dronehold import config
from dronehold.messages import REQUEST_ACTIONS
from dronehold.tui import keys
from dronehold.tui.teleop import split_keys

S = config.Settings()
TILT, GAZ, YAW = S.control.teleop_tilt, S.tui.teleop_gaz, S.tui.teleop_yaw

EXPECTED = {
    "x": ("hold", {"on": True}),
    "w": ("teleop", {"roll": 0.0, "pitch": -TILT, "gaz": 0.0, "yaw": 0.0}),
    "s": ("teleop", {"roll": 0.0, "pitch": TILT, "gaz": 0.0, "yaw": 0.0}),
    "a": ("teleop", {"roll": -TILT, "pitch": 0.0, "gaz": 0.0, "yaw": 0.0}),
    "d": ("teleop", {"roll": TILT, "pitch": 0.0, "gaz": 0.0, "yaw": 0.0}),
    "q": ("teleop", {"roll": 0.0, "pitch": 0.0, "gaz": GAZ, "yaw": 0.0}),
    "y": ("teleop", {"roll": 0.0, "pitch": 0.0, "gaz": -GAZ, "yaw": 0.0}),
    "z": ("teleop", {"roll": 0.0, "pitch": 0.0, "gaz": -GAZ, "yaw": 0.0}),
    "e": ("teleop", {"roll": 0.0, "pitch": 0.0, "gaz": 0.0, "yaw": -YAW}),
    "r": ("teleop", {"roll": 0.0, "pitch": 0.0, "gaz": 0.0, "yaw": YAW}),
    "Q": ("takeoff", {}),
    "Y": ("land", {}),
    "Z": ("land", {}),
    "E": ("emergency", {}),
    " ": ("emergency", {}),
    "t": ("ftrim", {}),
    "k": ("keyframe", {}),
    "i": ("init_map", {}),
}


@pytest.mark.parametrize("token", sorted(EXPECTED))
def test_each_key_sends_the_seed_request(token):
    binding = keys.lookup(token)
    assert binding is not None
    action, args = keys.request_for(binding, S)
    assert (action, args) == EXPECTED[token]
    assert action in REQUEST_ACTIONS


def test_local_keys_are_not_requests():
    for token, command in (("escape", "quit"), ("?", "help"), ("f1", "help"), ("p", "toggle_points")):
        b = keys.lookup(token)
        assert b.command == command and b.local
        with pytest.raises(ValueError):
            keys.request_for(b, S)


def test_magnitudes_follow_the_settings():
    s = S.replace(control={"teleop_tilt": 0.1}, tui={"teleop_gaz": 0.9})
    assert keys.request_for(keys.lookup("w"), s)[1]["pitch"] == pytest.approx(-0.1)
    assert keys.request_for(keys.lookup("q"), s)[1]["gaz"] == pytest.approx(0.9)


def test_unbound_keys():
    for token in ("b", "1", "X", "f2", "enter"):
        assert keys.lookup(token) is None


def test_textual_tokens():
    assert keys.token_from_textual("Q", "Q") == "Q"
    assert keys.token_from_textual("shift+q", None) == "Q"
    assert keys.token_from_textual("space", " ") == " "
    assert keys.token_from_textual("question_mark", "?") == "?"
    assert keys.token_from_textual("escape", "\x1b") == "escape"
    assert keys.token_from_textual("f1", None) == "f1"


def test_raw_terminal_bytes():
    assert split_keys(b"wQ x", False) == (["w", "Q", " ", "x"], b"")
    # F1 in xterm / vt / linux console forms, arrows ignored
    assert split_keys(b"\x1bOP\x1b[11~\x1b[[A\x1b[A", False) == (["f1", "f1", "f1"], b"")
    # a lone ESC waits for what follows; alone at the end it is the Esc key
    assert split_keys(b"\x1b", False) == ([], b"\x1b")
    assert split_keys(b"\x1b", True) == (["escape"], b"")
    assert split_keys(b"\x1b[1", False) == ([], b"\x1b[1")
    # Alt-x is not x (no accidental HOLD), Ctrl-C quits
    assert split_keys(b"\x1bx\x03", True) == (["escape"], b"")


def test_help_lists_every_binding():
    lines = keys.help_lines()
    assert len(lines) == len(keys.BINDINGS)
    text = "\n".join(lines)
    for word in ("Shift-Q", "Shift-E", "SPACE", "Esc", "F1", "HOLD", "EMERGENCY"):
        assert word in text
