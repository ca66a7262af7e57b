"""The operator's key map, shared by the textual TUI (`dronehold.tui.app`) and the
raw-terminal teleop (`dronehold.tui.teleop`), so both fly the drone the same way.

Keys follow the reference thesis (Škoda 2014, §6.2): X HOLD; W/S/A/D tilt forward/back/left/right (the
controller leaves HOLD on any teleop); Q/Y up/down (Z is an alias of Y for
QWERTZ/QWERTY confusion, as the thesis itself uses both); Shift-Q take off;
Shift-Y (Shift-Z) land; E/R yaw left/right; Shift-E emergency, with SPACE as a
second, big emergency key; T flat trim; K keyframe; I initialise the map; Esc
quit; ? or F1 help. P toggles the tracked points on the camera view. The map
view (map_view.py): M switches the layout (camera, map in its place, map beside
the trajectory), the arrows turn the map, +/- zoom it, 0 resets the view.

A key is identified by a *token*: the character it types ("w", "Q", " ") or, for
keys that type nothing, a name ("escape", "f1"). `token_from_textual` and the
teleop's byte decoder produce tokens; `lookup(token)` gives the binding;
`request_for(binding, settings)` gives the API action and its arguments.

Terminals send no key-release events: a held key arrives as a stream of
repeats. Motion bindings are therefore re-sent on every repeat, and the client
sends a zero teleop when repeats stop for `settings.tui.release_s` (the daemon
also expires teleop after `settings.control.teleop_expiry_s`).
"""

from __future__ import annotations

from dataclasses import dataclass

from dronehold.config import Settings

# Commands handled by the client itself, not sent to the daemon.
LOCAL_COMMANDS = ("quit", "help", "toggle_points", "map_layout", "map_turn", "map_zoom", "map_reset")


@dataclass(frozen=True)
class Binding:
    tokens: tuple[str, ...]     # key tokens that trigger it
    command: str                # an API action (messages.REQUEST_ACTIONS) or a LOCAL_COMMANDS entry
    label: str                  # what the help overlay says
    axis: str = ""              # teleop: "roll" | "pitch" | "gaz" | "yaw"; map_turn: "az" | "el"
    sign: float = 0.0           # teleop, map_turn, map_zoom: direction on that axis
    hold_on: bool = True        # hold only

    @property
    def motion(self) -> bool:
        """A teleop key: re-sent on every repeat, released by silence."""
        return self.command == "teleop"

    @property
    def local(self) -> bool:
        return self.command in LOCAL_COMMANDS


# Command signs are the messages.Command conventions: roll + = right,
# pitch - = nose down = forward, gaz + = up, yaw + = clockwise (right).
BINDINGS: tuple[Binding, ...] = (
    Binding(("x",), "hold", "HOLD here (any of W/S/A/D leaves it)"),
    Binding(("w",), "teleop", "tilt forward", axis="pitch", sign=-1.0),
    Binding(("s",), "teleop", "tilt back", axis="pitch", sign=+1.0),
    Binding(("a",), "teleop", "tilt left", axis="roll", sign=-1.0),
    Binding(("d",), "teleop", "tilt right", axis="roll", sign=+1.0),
    Binding(("q",), "teleop", "climb", axis="gaz", sign=+1.0),
    Binding(("y", "z"), "teleop", "descend", axis="gaz", sign=-1.0),
    Binding(("e",), "teleop", "yaw left", axis="yaw", sign=-1.0),
    Binding(("r",), "teleop", "yaw right", axis="yaw", sign=+1.0),
    Binding(("Q",), "takeoff", "take off"),
    Binding(("Y", "Z"), "land", "land"),
    Binding(("E", " "), "emergency", "EMERGENCY: motors off at once"),
    Binding(("t",), "ftrim", "flat trim (only when the drone stands level)"),
    Binding(("k",), "keyframe", "add a keyframe to the map"),
    Binding(("i",), "init_map", "initialise the map (press, move ~10 cm sideways, press)"),
    Binding(("p",), "toggle_points", "show/hide tracked points on the camera view"),
    Binding(("m",), "map_layout", "map view: camera / map in its place / map beside the trajectory"),
    Binding(("left",), "map_turn", "map: turn left (or drag with the mouse)", axis="az", sign=-1.0),
    Binding(("right",), "map_turn", "map: turn right", axis="az", sign=+1.0),
    Binding(("up",), "map_turn", "map: look from higher", axis="el", sign=+1.0),
    Binding(("down",), "map_turn", "map: look from lower", axis="el", sign=-1.0),
    Binding(("+", "="), "map_zoom", "map: zoom in (or the mouse wheel)", sign=+1.0),
    Binding(("-",), "map_zoom", "map: zoom out", sign=-1.0),
    Binding(("0",), "map_reset", "map: reset the view"),
    Binding(("?", "f1"), "help", "this help"),
    Binding(("escape",), "quit", "quit the client (the daemon keeps flying)"),
)

_BY_TOKEN: dict[str, Binding] = {tok: b for b in BINDINGS for tok in b.tokens}
assert len(_BY_TOKEN) == sum(len(b.tokens) for b in BINDINGS), "a key is bound twice"

# How the help and the footer spell a token.
_TOKEN_NAMES = {" ": "SPACE", "escape": "Esc", "f1": "F1", "?": "?", "left": "←", "right": "→", "up": "↑",
                "down": "↓"}


def token_name(token: str) -> str:
    if token in _TOKEN_NAMES:
        return _TOKEN_NAMES[token]
    if len(token) == 1 and token.isupper():
        return f"Shift-{token}"
    return token.upper()


def lookup(token: str) -> Binding | None:
    return _BY_TOKEN.get(token)


def token_from_textual(key: str, character: str | None) -> str:
    """A textual Key event's (key, character) -> our token.
    Printable characters are taken as typed (so Shift-Q is "Q"); "shift+q" comes
    from terminals with the kitty keyboard protocol and means the same."""
    if key == "escape":
        return "escape"
    if character is not None and len(character) == 1 and character.isprintable():
        return character
    if key.startswith("shift+") and len(key) == len("shift+") + 1:
        return key[-1].upper()
    return key


def zero_teleop() -> dict[str, float]:
    return {"roll": 0.0, "pitch": 0.0, "gaz": 0.0, "yaw": 0.0}


def magnitude(axis: str, settings: Settings) -> float:
    if axis in ("roll", "pitch"):
        return settings.control.teleop_tilt
    if axis == "gaz":
        return settings.tui.teleop_gaz
    return settings.tui.teleop_yaw


def request_for(binding: Binding, settings: Settings) -> tuple[str, dict]:
    """The API action and args a (non-local) binding sends."""
    if binding.local:
        raise ValueError(f"{binding.command} is handled by the client, not sent")
    if binding.motion:
        args = zero_teleop()
        args[binding.axis] = binding.sign * magnitude(binding.axis, settings)
        return "teleop", args
    if binding.command == "hold":
        return "hold", {"on": binding.hold_on}
    return binding.command, {}


def help_lines() -> list[str]:
    """One line per binding: keys, then what they do (help overlay, teleop --help)."""
    rows = [(" / ".join(token_name(t) for t in b.tokens), b.label) for b in BINDINGS]
    width = max(len(k) for k, _ in rows)
    return [f"{k:<{width}}  {text}" for k, text in rows]


FOOTER = "X hold WASD tilt Q/Y ↑↓ ⇧Q takeoff ⇧Y land E/R yaw M map ? help"
FOOTER_EMERGENCY = "SPACE/⇧E EMERGENCY"
