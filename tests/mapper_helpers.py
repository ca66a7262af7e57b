"""Helpers shared by the mapper tests (the room renderer is the `room_renderer` fixture in conftest.py)."""

from dronehold.geometry import pose16
from dronehold.messages import Keyframe


def keyframe_message(img, t, reason, T_map_from_cam=None, n=0):
    """A Keyframe message carrying a rendered grey image (and the tracker's pose, if any)."""
    return Keyframe(t=t, frame_number=n, reason=reason, width=img.shape[1], height=img.shape[0], image=img.tobytes(),
                    T_map_from_cam=pose16(T_map_from_cam) if T_map_from_cam is not None else [], quality="good")
