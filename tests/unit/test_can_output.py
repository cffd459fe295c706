"""The daemon's CAN output pieces in process: the loop adapter, ESC telemetry messages, fault codes."""
from __future__ import annotations

import math

import numpy as np
import pytest

from wire import mavlink_esc, telemetry
from wire.mavlink import new_mav
from daemon.outputs import CanOutput
from wire.dronecan import EscState, EscStatus


def _rep(flags, held=()):
    out = []
    for i, f in enumerate(flags):
        kw = {}
        if f != "missing":
            kw = dict(rpm=100 * (i + 1) * (-1) ** i, current=0.5 * i, voltage=48.0, temperature=273.15 + 20 + i,
                      error_count=i)
        out.append(EscStatus(thruster=i, esc_index=i, state=EscState(f), error_held=i in held, **kw))
    return out


def test_esc_messages_pack_and_parse_as_common_xml_defines_them():
    assert mavlink_esc.MAVLink_esc_info_message.crc_extra == 251          # as the C headers of common.xml
    assert mavlink_esc.MAVLink_esc_status_message.crc_extra == 10
    assert mavlink_esc.MAVLink_esc_info_message.unpacker.size == 46
    assert mavlink_esc.MAVLink_esc_status_message.unpacker.size == 57
    rep = _rep(["ok", "stale", "missing", "error", "ok", "ok"], held={4})
    msgs = telemetry.esc_messages(rep, 123456, 70000)
    assert [m.get_type() for m in msgs] == ["ESC_STATUS", "ESC_INFO", "ESC_STATUS", "ESC_INFO"]
    tx, rx = new_mav(1, 191), new_mav(255, 190)
    back = rx.parse_buffer(b"".join(m.pack(tx) for m in msgs))
    assert [m.get_type() for m in back] == ["ESC_STATUS", "ESC_INFO", "ESC_STATUS", "ESC_INFO"]
    s0, i0, s4, i4 = back
    assert (s0.index, i0.index, s4.index, i4.index) == (0, 0, 4, 4)
    assert s0.rpm == [100, -200, 0, -400] and s4.rpm == [500, -600, 0, 0]
    assert s0.voltage == [48.0, 48.0, 0.0, 48.0] and s4.current == [2.0, 2.5, 0.0, 0.0]
    assert i0.count == 6 and i0.connection_type == mavlink_esc.ESC_CONNECTION_TYPE_CAN
    assert i0.info == i4.info == 0b111001                 # ok, error, ok, ok online; stale, missing not
    assert i0.failure_flags == [0, 0, 0, 64] and i4.failure_flags == [64, 0, 0, 0]
    assert i0.error_count == [0, 1, 0, 3] and i0.counter == 70000 & 0xFFFF
    assert i0.temperature == [2000, 2100, 32767, 2300] and i4.temperature[2:] == [32767, 32767]
    assert s0.time_usec == 123456


def test_fault_codes():
    F = telemetry.Fault
    assert (F.NONE, F.ODOM_MISSING, F.ODOM_STALE, F.ODOM_INSANE, F.LAW) == (0, 1, 2, 3, 4)
    assert (F.CAN_LINK, F.NOT_HEALTHY, F.INTERNAL, F.OTHER) == (5, 6, 7, 9)
    assert set(telemetry.FAULT_NAMES) == set(F) and F.CAN_LINK.label == "CAN link lost"
    assert {"fault", "can_link", "esc_fault_mask", "esc_status_rx"} <= set(telemetry.INDEX)


class FakeDev:
    def __init__(self):
        self.settings = type("S", (), {"status_timeout_s": 0.3, "error_hold_s": 1.0, "failsafe_on_link_loss": True})()
        self.n_thrusters = 3
        self.t = 100.0
        self.clock = lambda: self.t
        self.flags = ["ok", "ok", "ok"]
        self.link_ok = True
        self.link_reason = ""
        self.raise_on_send = False
        self.sent = []
        self.status_rx = 7

    def send_commands(self, u):
        if self.raise_on_send:
            raise RuntimeError("driver bug")
        self.sent.append(np.array(u))
        return self.link_ok

    def status_report(self, now, timeout_s):
        assert now == self.t and timeout_s == 0.3
        return [EscStatus(thruster=i, esc_index=i, state=EscState(f)) for i, f in enumerate(self.flags)]

    def poll(self):
        raise OSError("poll failed")

    def tick(self):
        pass

    def close(self):
        pass


def test_can_output_adapter_holds_errors_reports_link_changes_never_raises():
    dev = FakeDev()
    o = CanOutput(dev)
    assert o.failsafe_on_link_loss and o.error_hold_s == 1.0 and o.n == 3
    assert o.send(np.zeros(3), 0, False) and o.sent == 1 and o.failed == 0
    dev.raise_on_send = True
    assert o.send(np.zeros(3), 0, False) is False and o.failed == 1
    o.service(0.0)
    assert o.service_errors == 1                                # a failing poll is counted, not raised
    assert [r.state.value for r in o.esc_report()] == ["ok"] * 3 and o.esc_fault_mask == 0
    dev.flags = ["ok", "error", "stale"]
    assert [r.state.value for r in o.esc_report()] == ["ok", "error", "stale"] and o.esc_fault_mask == 0b110
    dev.flags = ["ok", "ok", "ok"]
    dev.t += 0.5                                                # within error_hold_s: still flagged
    rep = o.esc_report()
    assert [r.state.value for r in rep] == ["ok", "error", "ok"] and rep[1].error_held and o.esc_fault_mask == 0b10
    dev.t += 0.6
    assert [r.state.value for r in o.esc_report()] == ["ok"] * 3 and o.esc_fault_mask == 0
    # link transitions: reported once each
    assert o.link_change() is None
    dev.link_ok, dev.link_reason = False, "recv: CanOperationError: socket disconnected"
    assert o.link_change() == (False, "recv: CanOperationError: socket disconnected")
    assert o.link_change() is None and not o.link_ok
    dev.link_ok = True
    assert o.link_change() == (True, "") and o.link_change() is None
    c = o.counters()
    assert c["sent"] == 2 and c["failed"] == 1 and "send_us_p50" in c and "service_us_p99" in c


def test_can_output_reports_a_link_down_at_start():
    dev = FakeDev()
    dev.link_ok, dev.link_reason = False, "open: OSError: no such device"
    o = CanOutput(dev)
    assert o.link_change() == (False, "open: OSError: no such device")


def test_make_output_opens_virtual_bus_and_sends_one_transfer_per_call():
    import can

    from wire.dronecan import make_output

    bus = can.Bus(interface="virtual", channel="rt-can-output-test")
    o = CanOutput(make_output({"interface": "virtual", "channel": "rt-can-output-test", "node_id": 12,
                               "esc_indices": [1, 0]}, 2))
    try:
        assert o.link_ok and o.dev.node_id == 12
        assert o.send(np.array([0.5, -math.inf]), 0, True)
        frames = [bus.recv(1.0)]
        assert frames[0] is not None and bus.recv(0.05) is None   # 2 thrusters: one frame
        assert frames[0].arbitration_id == (8 << 24) | (1030 << 8) | 12
        assert bytes(frames[0].data)[-1] == 0xC0                 # start, end, toggle 0, transfer id 0
    finally:
        o.close()
        bus.shutdown()


@pytest.mark.parametrize("bad", [{"interface": "virtual"}, {"interface": "virtual", "channel": "x", "foo": 1}])
def test_make_output_validates(bad):
    from wire.dronecan import make_output
    from vehicle.params import ConfigError

    with pytest.raises(ConfigError, match=r"^can\."):
        make_output(bad, 2)


def test_make_output_accepts_parsed_settings():
    from wire.dronecan import CanSettings, make_output, parse_can_table

    st = parse_can_table({"interface": "virtual", "channel": "rt-can-settings-test", "node_id": 13,
                          "esc_indices": [2, 0, 1], "error_hold_s": 3.5}, 3)
    assert isinstance(st, CanSettings)
    dev = make_output(st, 3)
    try:
        assert dev.settings is st and dev.node_id == 13 and dev.esc_indices == [2, 0, 1] and dev.link_ok
        assert CanOutput(dev).error_hold_s == 3.5
    finally:
        dev.close()
    with pytest.raises(ValueError, match="3 ESC indices for 2 thrusters"):
        make_output(st, 2)


def test_esc_report_is_typed_and_hold_keeps_an_error_visible():
    dev = FakeDev()
    o = CanOutput(dev)
    dev.flags = ["error", "ok", "missing"]
    rep = o.esc_report()
    assert all(isinstance(r, EscStatus) for r in rep)
    assert [r.state for r in rep] == [EscState.ERROR, EscState.OK, EscState.MISSING]
    assert [r.error_held for r in rep] == [True, False, False] and o.esc_fault_mask == 0b101
    assert [r.state.online for r in rep] == [True, True, False]


# ---- the loop with output = "both" on python-can's virtual bus (in process) ------------------------------------

@pytest.mark.parametrize("failsafe", [False, True])
def test_daemon_both_outputs_link_loss(failsafe, tmp_path):
    import os

    from daemon.config import config_from_dict
    from tests.unit.test_daemon_unit import build_daemon
    from wire.mavlink import odometry

    cfg = config_from_dict({
        "vehicle": "odin", "output": "both",
        "links": {"vehicle": "udpout:127.0.0.1:9", "gcs": ""},
        "loop": {"clock": "lockstep"}, "arming": {"auto_arm": True, "arm_healthy_s": 0.0},
        "safety": {"freshness_timeout_s": 5.0, "recovery_s": 0.05},
        "reference": {"type": "paper_dubins", "frame": "paper", "z_d": -2.0},
        "can": {"interface": "virtual", "channel": f"rt-loop-{os.getpid()}-{failsafe}",
                "failsafe_on_link_loss": failsafe, "reopen_interval_s": 60.0},
    })
    d = build_daemon(cfg)
    mav_sent = []
    mav, can_out = d.outputs
    assert mav.name == "mavlink" and can_out.name == "can" and d.outputs.can == [can_out]
    assert can_out.dev.settings is cfg.can_settings             # the [can] table parsed once, by the config
    real = mav.send
    mav.send = lambda c, t, armed: (mav_sent.append((np.array(c), armed)), real(c, t, armed))[1]
    eta, nu = np.array([1.0, 1.0, 1.4, 0.17, 0.17, -0.35]), np.zeros(6)
    k = [0]

    def tick():
        t_us = k[0] * 10000
        k[0] += 1
        m = odometry(t_us, eta, nu)
        accepted, _ = d.on_odometry(m, d.clock(), tick=True)
        assert accepted
        d.periodic()

    try:
        for _ in range(5):
            tick()
        assert mav_sent[-1][1] and np.abs(mav_sent[-1][0]).max() > 0 and can_out.sent == 5
        F = telemetry.INDEX
        v = d.telemetry_values(d.clock())
        assert v[F["can_link"]] == 1.0 and v[F["fault"]] == 0 and v[F["mode"]] == 1
        can_out.dev.bus.raw.shutdown()                       # the adapter is gone under the daemon
        tick()                                            # this tick's CAN send fails: link down
        assert not can_out.link_ok and any(t.startswith("rtd: CAN link lost") for _, t in d.links.vehicle.statustexts())
        tick()
        v = d.telemetry_values(d.clock())
        assert v[F["can_link"]] == 0.0
        if failsafe:
            assert not mav_sent[-1][1] and not mav_sent[-1][0].any()          # neutral on MAVLink
            assert v[F["mode"]] == 2 and v[F["fault"]] == telemetry.Fault.CAN_LINK
            assert any(t == "rtd: FAILSAFE CAN link lost; neutral" for _, t in d.links.vehicle.statustexts())
        else:
            assert mav_sent[-1][1] and np.abs(mav_sent[-1][0]).max() > 0      # MAVLink carries on
            assert v[F["mode"]] == 1 and v[F["fault"]] == 0
        assert v[F["cmd_tx_errors"]] >= 1
    finally:
        d.close()
