import msgpack
import pytest
from hypothesis import given, settings as hsettings, strategies as st

from dronehold import messages as m
from dronehold.errors import MessageError


def test_round_trip_every_type():
    for name, cls in m.message_types().items():
        msg = cls(t=1.5, seq=3)
        back = m.decode(m.encode(msg))
        assert back == msg and back.TYPE == name


def test_event_builder_fills_the_fields_it_is_given():
    ev = m.event("mapper", 2.5, "init_failed", "too little parallax", kind="error", severity="warning")
    assert ev == m.Event(t=2.5, source="mapper", kind="error", name="init_failed", active=True,
                         text="too little parallax", severity="warning")
    assert m.event("link", 1.0, "command_stale", "commands resumed", active=False).active is False
    with pytest.raises(TypeError):
        m.event("link", 1.0, "x", "y", "error")     # kind and severity only by keyword  # type: ignore[misc]


def test_frame_is_one_part_with_image_bytes():
    img = bytes(range(256)) * 900
    f = m.Frame(t=2.0, width=640, height=360, image=img, frame_number=7)
    data = m.encode(f)
    assert isinstance(data, bytes)
    assert m.decode(data).image == img


@pytest.mark.parametrize("payload, word", [
    ({"v": 1, "type": "nope", "t": 0.0}, "unknown message type"),
    ({"v": 99, "type": "state"}, "schema version"),
    ({"v": 1, "type": "state", "x": "far"}, "state.x"),
    ({"v": 1, "type": "state", "bogus": 1}, "unknown field"),
    ({"v": 1, "type": "navdata", "options": [1, "a"]}, "navdata.options"),
    ([1, 2, 3], "map"),
])
def test_malformed_rejected(payload, word):
    with pytest.raises(MessageError, match=word):
        m.decode(msgpack.packb(payload))


def test_numpy_values_are_a_clear_error():
    import numpy as np
    with pytest.raises(MessageError, match="tolist"):
        m.encode(m.Navdata(options=[np.int64(1)]))  # type: ignore[list-item]


@hsettings(max_examples=300, deadline=None)
@given(st.binary(max_size=512))
def test_random_bytes_never_raise_other_errors(data):
    try:
        m.decode(data)
    except MessageError:
        pass


@hsettings(max_examples=200, deadline=None)
@given(st.dictionaries(st.sampled_from(["v", "type", "t", "seq", "x", "image", "args", "kind"]),
                       st.one_of(st.integers(-2**63, 2**63 - 1), st.floats(), st.text(max_size=5), st.binary(max_size=5),
                                 st.none(), st.lists(st.integers(-2**31, 2**31), max_size=3)), max_size=6))
def test_random_maps_never_raise_other_errors(d):
    d.setdefault("v", 1)
    try:
        m.decode(msgpack.packb(d))
    except MessageError:
        pass
