"""The controller's stale_state failsafe measures the age of a state from the
arrival of the navdata behind it, not from its capture time t (= arrival -
delays.navdata_s): as the EKF stage publishes them in the process runtime."""

from dronehold.config import Settings
from dronehold.controller.stage import ControllerStage
from dronehold.messages import Event, Navdata, OperatorRequest, PredictedState

FLYING = 3 << 16
SETTINGS = Settings()
NAV_DELAY_S = SETTINGS.delays.navdata_s
HORIZON_S = SETTINGS.delays.control_s


def _nav(arrival: float) -> Navdata:
    return Navdata(t=arrival - NAV_DELAY_S, t_arrival=arrival, ctrl_state=FLYING, battery_pct=80)


def _predicted(arrival: float) -> PredictedState:
    # what EkfStage publishes for the navdata that arrived at `arrival`
    capture = arrival - NAV_DELAY_S
    return PredictedState(t=capture + HORIZON_S, horizon_s=HORIZON_S, z=1.0, vision="good", flying=True)


def _stale_on(msgs) -> list[Event]:
    return [m for m in msgs if isinstance(m, Event) and m.kind == "failsafe" and m.name == "stale_state" and m.active]


def test_stale_state_counts_from_the_navdata_arrival():
    st = ControllerStage(SETTINGS)
    t = 0.0
    for k in range(100):                                  # 1 s of navdata + states at 100 Hz
        t = round(0.01 * (k + 1), 6)
        st.handle(_nav(t))
        st.handle(_predicted(t))
        st.tick(t)
    st.handle(OperatorRequest(t=t, request_id="h", action="hold", args={}))
    last_state_arrival = t
    fired_at = None
    while t < last_state_arrival + 0.3:                  # states stop, navdata goes on
        t = round(t + 0.005, 6)
        out = st.handle(_nav(t)) + st.tick(t)
        if _stale_on(out) and fired_at is None:
            fired_at = t
    stale_s = SETTINGS.failsafe.stale_state_s
    assert fired_at is not None
    # not before stale_state_s after the arrival (counted from t it fired ~navdata_s earlier)
    assert last_state_arrival + stale_s <= fired_at <= last_state_arrival + stale_s + 0.03


def test_command_state_t_is_the_capture_time_of_the_navdata_behind_it():
    st = ControllerStage(SETTINGS)
    cmds = []
    for k in range(20):
        t = round(0.01 * (k + 1), 6)
        st.handle(_nav(t))
        cmds += [m for m in st.handle(_predicted(t)) if m.TYPE == "command"]
        st.tick(t)
    assert cmds
    for c in cmds:
        # a navdata captured at state_t arrived at state_t + navdata_s, before the command
        assert c.state_t + NAV_DELAY_S <= c.t + 1e-9
        assert abs(round((c.state_t + NAV_DELAY_S) / 0.01) * 0.01 - (c.state_t + NAV_DELAY_S)) < 1e-6
