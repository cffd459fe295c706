"""rtd on a MAVLink network, in process on 127.0.0.1: link classes, client table, ACK to the sender only,
addressing, vehicle-link peer lock, STATUSTEXT rate limit, per-client telemetry rates, identity, reads that
yield to the tick deadline, signing on the GCS link, `rtd --check` warning.

Sockets bind 127.0.0.1 with ephemeral ports; every loop is bounded in count and time."""
from __future__ import annotations

import select
import socket
import time

import numpy as np

import pytest

from daemon.config import config_from_dict
from daemon.gcs import GcsStreams
from daemon.link_set import LinkSet, TokenBucket
from tests.unit.test_daemon_unit import FakeClock, CaptureOutput, base_config, with_key
from vehicle.params import ConfigError
from wire import telemetry
from wire.mavlink import (M, Link, SerialLink, TcpLink, UdpInLink, UdpOutLink, heartbeat, new_mav, open_link,
                          parse_url)
from wire.signing import SigningState

KEY = bytes(range(1, 33))


def hb():
    return heartbeat(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, M.MAV_STATE_ACTIVE)


def port_of(lk) -> int:
    return int(lk.local_address.rsplit(":", 1)[1])


def drain(lk, want: int = 1, timeout: float = 2.0) -> list:
    """(peer, msg) pairs read from `lk` until `want` arrived or `timeout`."""
    out = []
    end = time.monotonic() + timeout
    while len(out) < want and time.monotonic() < end:
        if select.select([lk], [], [], 0.05)[0]:
            out.extend(lk.read_peers())
    return out


class Sender:
    """A plain UDP socket that sends MAVLink frames to a port (its own ephemeral source port)."""

    def __init__(self, port: int, sys_id: int = 255, signing: SigningState | None = None):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.dest = ("127.0.0.1", port)
        self.mav = new_mav(sys_id, 190, signing)
        self.addr = self.sock.getsockname()

    def send(self, msg):
        if hasattr(self.mav, "before_send"):          # a SignedMAVLink: timestamp from the wall clock
            self.mav.before_send()
        buf = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        self.sock.sendto(buf, self.dest)

    def recv_all(self, timeout: float = 0.3) -> list:
        mav = new_mav(1, 1)
        out = []
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if not select.select([self.sock], [], [], 0.02)[0]:
                continue
            try:
                data = self.sock.recv(65535)
            except BlockingIOError:
                continue
            out.extend(m for m in (mav.parse_buffer(data) or []) if m.get_type() != "BAD_DATA")
        return out

    def close(self):
        self.sock.close()


def test_one_class_per_transport_behind_one_factory():
    a = open_link("udpin:127.0.0.1:0", "a")
    b = Link(f"udpout:127.0.0.1:{port_of(a)}", "b")
    try:
        assert type(a) is UdpInLink and type(b) is UdpOutLink and isinstance(a, Link) and isinstance(b, Link)
        assert parse_url("tcp:127.0.0.1:5760").kind == TcpLink.kind and SerialLink.kind == "serial"
        b.send(hb())
        got = drain(a)
        assert [m.get_type() for _, m in got] == ["HEARTBEAT"] and got[0][0] == tuple(b._sock.getsockname())
        assert a.has_peer and TcpLink.stream and SerialLink.stream and not UdpInLink.stream
    finally:
        a.close()
        b.close()


def test_client_table_bounded_oldest_idle_dropped_and_send_to_one_peer():
    srv = open_link("udpin:127.0.0.1:0", "gcs", max_clients=4)
    senders = [Sender(port_of(srv)) for _ in range(10)]
    try:
        for s in senders:
            s.send(hb())
            drain(srv)
        assert len(srv.clients) == 4 and srv.clients_dropped == 6
        assert set(srv.clients) == {s.addr for s in senders[-4:]}                 # the newest four stay
        senders[6].send(hb())                                                     # 6 talks again: newest
        drain(srv)
        Sender(port_of(srv)).send(hb())
        drain(srv)
        assert senders[6].addr in srv.clients and senders[7].addr not in srv.clients     # 7 was idle longest
        srv.send_to(senders[8].addr, M.MAVLink_command_ack_message(400, 0, 0, 0, 255, 190))
        assert [m.get_type() for m in senders[8].recv_all()] == ["COMMAND_ACK"]
        assert senders[9].recv_all(0.1) == []                                     # nobody else got it
    finally:
        srv.close()
        for s in senders:
            s.close()


def test_read_budget_zero_reads_nothing_and_max_datagrams_bounds_a_batch():
    srv = open_link("udpin:127.0.0.1:0", "v")
    s = Sender(port_of(srv))
    try:
        for _ in range(50):
            s.send(hb())
        time.sleep(0.05)
        assert srv.read_peers(4096, 0.0) == []                                    # deadline passed: no read
        assert len(srv.read_peers(10, 1.0)) == 10                                 # one batch: 10 datagrams
        assert len(drain(srv, 40)) == 40                                          # nothing lost, only later
    finally:
        srv.close()
        s.close()


def test_vehicle_link_locks_to_first_peer_and_rejects_others_counted():
    v = open_link("udpin:127.0.0.1:0", "vehicle", lock_peer=True)
    first, other = Sender(port_of(v), 1), Sender(port_of(v), 1)
    try:
        first.send(hb())
        assert len(drain(v)) == 1 and v.locked_peer == first.addr
        for _ in range(5):
            other.send(hb())
        first.send(hb())
        got = drain(v, 1)
        assert [p for p, _ in got] == [first.addr] and v.peer_rejected == 5
        assert list(v.clients) == [first.addr]
        v.send(hb())                                                               # commands go to the lock
        assert first.recv_all() and other.recv_all(0.1) == []
    finally:
        v.close()
        first.close()
        other.close()


def test_configured_vehicle_peer_is_the_only_one():
    a, b = Sender(1), Sender(1)
    v = open_link("udpin:127.0.0.1:0", "vehicle", peer=f"127.0.0.1:{b.addr[1]}")
    try:
        a.dest = b.dest = ("127.0.0.1", port_of(v))
        a.send(hb())
        b.send(hb())
        got = drain(v, 2, 0.5)
        assert [p for p, _ in got] == [b.addr] and v.peer_rejected == 1 and v.locked_peer == b.addr
    finally:
        v.close()
        a.close()
        b.close()


def test_signed_link_serves_only_authenticated_peers():
    srv = open_link("udpin:127.0.0.1:0", "gcs", signing=SigningState(KEY, 1, allow_unsigned=("HEARTBEAT",)))
    plain, wrong, good = (Sender(port_of(srv)), Sender(port_of(srv), signing=SigningState(bytes(32))),
                          Sender(port_of(srv), signing=SigningState(KEY)))
    try:
        plain.send(hb())                      # allow-listed unsigned: read, but the sender is not served
        wrong.send(hb())
        got = drain(srv, 1, 0.5)
        assert [m.get_type() for _, m in got] == ["HEARTBEAT"] and srv.clients == {}
        good.send(hb())
        drain(srv)
        assert list(srv.clients) == [good.addr] and srv.auth_rejected == 1
        assert srv.rx_errors["bad_signature"] == 1 and srv.rx_error_total == 0   # not transport damage
        srv.send(hb())
        rx = good.recv_all()
        assert rx and all(m.get_signed() is False for m in rx)    # (a plain parser: signature not checked)
    finally:
        srv.close()
        for s in (plain, wrong, good):
            s.close()


def test_statustext_token_bucket_drops_are_counted():
    b = TokenBucket(5.0, 3, now=0.0)
    assert [b.take(0.0) for _ in range(5)] == [True, True, True, False, False]
    assert b.take(0.1) is False and b.take(0.2) is True              # 5 per second refill
    v = open_link("udpin:127.0.0.1:0", "vehicle")
    g = open_link("udpin:127.0.0.1:0", "gcs")
    try:
        ls = LinkSet(v, g, statustext_rate_hz=5.0, statustext_burst=10)
        sent = sum(ls.statustext(4, f"rtd: arm rejected {i}") for i in range(1000))
        assert sent == 10 and ls.statustext_dropped == 990
        assert ls.statustext_links == [g]                              # not on the vehicle link ...
        assert LinkSet(v, g, statustext_on_vehicle=True).statustext_links == [g, v]   # ... unless configured
    finally:
        v.close()
        g.close()


def test_gcs_streams_per_client_intervals():
    st = GcsStreams(10.0, t0=0.0)
    a, b = ("127.0.0.1", 1), ("127.0.0.1", 2)
    assert st.set_interval(a, M.MAVLINK_MSG_ID_DEBUG_FLOAT_ARRAY, 500_000) == M.MAV_RESULT_ACCEPTED   # 2 Hz
    assert st.set_interval(a, M.MAVLINK_MSG_ID_NAMED_VALUE_FLOAT, -1) == M.MAV_RESULT_ACCEPTED       # off
    assert st.set_interval(a, M.MAVLINK_MSG_ID_ODOMETRY, 100_000) == M.MAV_RESULT_DENIED             # not ours
    assert st.set_interval(b, M.MAVLINK_MSG_ID_DEBUG_FLOAT_ARRAY, 1) == M.MAV_RESULT_ACCEPTED         # capped
    counts = {a: 0, b: 0}
    nvf = 0
    for k in range(1000):                                   # 10 s in 10 ms steps
        now = k * 0.01
        for p in (a, b):
            due = st.due(p, now)
            counts[p] += M.MAVLINK_MSG_ID_DEBUG_FLOAT_ARRAY in due
            nvf += p == a and M.MAVLINK_MSG_ID_NAMED_VALUE_FLOAT in due
    assert 19 <= counts[a] <= 21 and 490 <= counts[b] <= 510 and nvf == 0
    st.forget_except([b])
    assert st.interval(a, M.MAVLINK_MSG_ID_DEBUG_FLOAT_ARRAY) == st.default_interval


def test_heartbeat_identity_and_shared_mode_enum():
    for mode, armed, status in ((telemetry.RtdMode.DISARMED, False, M.MAV_STATE_STANDBY),
                                (telemetry.RtdMode.ACTIVE, True, M.MAV_STATE_ACTIVE),
                                (telemetry.RtdMode.FAILSAFE, True, M.MAV_STATE_CRITICAL)):
        h = telemetry.heartbeat_for(int(mode), armed, mode == telemetry.RtdMode.FAILSAFE)
        assert h.type == M.MAV_TYPE_ONBOARD_CONTROLLER and h.autopilot == M.MAV_AUTOPILOT_INVALID
        assert bool(h.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED) == armed
        assert h.base_mode & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED and h.system_status == status
        assert telemetry.decode_mode(h.custom_mode) is mode
    assert telemetry.decode_mode(77) is None
    from rtctl.status import mode_name
    assert mode_name(2) == "failsafe" and mode_name(9) == "unknown(9)"


# ---- the daemon: ACK to the sender, broadcast ignored, deadline-bounded reads -------------------------------

def gcs_daemon(tmp_path=None, **keys):
    d = base_config()
    d = with_key(d, "links.vehicle", "udp:127.0.0.1:0")         # (udp: = udpin:, a distinct string)
    d = with_key(d, "links.gcs", "udpin:127.0.0.1:0")
    for k, v in keys.items():
        d = with_key(d, k.replace("__", "."), v)
    cfg = config_from_dict(d)
    clock = FakeClock()
    from daemon.assemble import open_links
    from daemon.loop import Daemon
    return Daemon(cfg, open_links(cfg), [CaptureOutput()], clock=clock), clock


def serve_gcs_until(dm, n_datagrams: int, timeout: float = 15.0) -> int:
    """`dm.service_links` whenever the GCS link is readable, until it has received `n_datagrams` in all or
    `timeout` ran out; returns the count. One call reads a bounded batch (READ_MAX, a 2 ms wall-clock
    budget), so on a loaded machine it may read only part of what was sent; waiting on the link (not a
    fixed sleep) spends no GCS quota on empty reads."""
    g = dm.links.gcs
    end = time.monotonic() + timeout
    while g.rx_datagrams < n_datagrams and time.monotonic() < end:
        if select.select([g], [], [], 0.05)[0]:
            dm.service_links(False)
    return g.rx_datagrams


def test_ack_only_to_the_sender_and_broadcast_arm_ignored():
    dm, clock = gcs_daemon()
    g = dm.links.gcs
    a, b = Sender(port_of(g)), Sender(port_of(g), sys_id=254)
    try:
        for s in (a, b):
            s.send(hb())
        serve_gcs_until(dm, 2)
        assert len(g.clients) == 2
        for s in (a, b):
            s.recv_all(0.05)
        a.send(M.MAVLink_command_long_message(1, 191, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 21196, 0, 0, 0, 0, 0))
        assert serve_gcs_until(dm, 3) == 3
        got_a = [m for m in a.recv_all() if m.get_type() == "COMMAND_ACK"]
        assert len(got_a) == 1 and got_a[0].result == M.MAV_RESULT_ACCEPTED and dm.safety.armed
        assert not [m for m in b.recv_all(0.1) if m.get_type() == "COMMAND_ACK"]
        # a broadcast disarm (and an unknown broadcast command) from b: no effect, no answer, counted
        b.send(M.MAVLink_command_long_message(0, 0, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 0, 0, 0, 0, 0, 0))
        b.send(M.MAVLink_command_long_message(0, 0, M.MAV_CMD_DO_SET_MODE, 0, 1, 0, 0, 0, 0, 0, 0))
        assert serve_gcs_until(dm, 5) == 5
        assert dm.safety.armed and dm.commands.ignored["broadcast"] == 2
        assert not [m for m in b.recv_all(0.1) + a.recv_all(0.1) if m.get_type() == "COMMAND_ACK"]
        # REQUEST_MESSAGE: the requested message to the requester only
        b.send(M.MAVLink_command_long_message(1, 191, M.MAV_CMD_REQUEST_MESSAGE, 0,
                                              M.MAVLINK_MSG_ID_DEBUG_FLOAT_ARRAY, 0, 0, 0, 0, 0, 0))
        assert serve_gcs_until(dm, 6) == 6
        assert {m.get_type() for m in b.recv_all()} >= {"COMMAND_ACK", "DEBUG_FLOAT_ARRAY"}
        assert "DEBUG_FLOAT_ARRAY" not in {m.get_type() for m in a.recv_all(0.1)}
    finally:
        dm.close()
        a.close()
        b.close()


def test_no_link_is_read_after_the_tick_deadline():
    dm, clock = gcs_daemon()
    v = dm.links.vehicle
    s = Sender(port_of(v), sys_id=1)
    try:
        for _ in range(5):
            s.send(hb())
        time.sleep(0.05)
        dm.service_links(False, deadline=clock() - 1e-3)           # late: nothing is read
        assert v.rx_msgs == 0
        dm.service_links(False, deadline=clock() + 10.0)
        assert v.rx_msgs == 5
    finally:
        dm.close()
        s.close()


def test_signing_config_and_warnings(tmp_path, capsys):
    from daemon.main import check_warnings
    key = tmp_path / "rtd.key"
    key.write_text("a passphrase\n")
    d = with_key(base_config(), "signing.key_file", str(key))
    cfg = config_from_dict(d)
    assert cfg.signing_key is not None and cfg.signing.state_path == str(key) + ".state.json"
    assert check_warnings(cfg) == []
    assert "anyone who can reach" in check_warnings(config_from_dict(base_config()))[0]
    for k, v, msg in (("signing.allow_unsigned", ["COMMAND_LONG"], "signing.allow_unsigned"),
                      ("signing.allow_unsigned", ["NO_SUCH_MSG"], "signing.allow_unsigned"),
                      ("signing.key_file", str(tmp_path / "none.key"), "signing.key_file"),
                      ("links.max_gcs_clients", 0, "links.max_gcs_clients"),
                      ("links.vehicle_peer", "nonsense", "links.vehicle_peer")):
        dd = with_key(base_config(), k, v)
        if k == "signing.allow_unsigned":
            dd = with_key(dd, "signing.key_file", str(key))
        with pytest.raises(ConfigError, match="^" + msg.replace(".", r"\.")):
            config_from_dict(dd)
    dd = with_key(with_key(base_config(), "signing.key_file", str(key)), "signing.state_file",
                  str(tmp_path / "no" / "such" / "dir" / "s.json"))
    with pytest.raises(ConfigError, match=r"^signing\.state_file"):
        config_from_dict(dd)


def test_daemon_without_key_says_anyone_can_command_it():
    dm, clock = gcs_daemon()
    g = dm.links.gcs
    a = Sender(port_of(g))
    try:
        a.send(hb())
        assert serve_gcs_until(dm, 1) == 1
        dm.announce_signing()
        texts = "".join(m.text if isinstance(m.text, str) else m.text.decode()
                        for m in a.recv_all() if m.get_type() == "STATUSTEXT")
        assert "anyone on the GCS link can arm" in texts
    finally:
        dm.close()
        a.close()


def test_daemon_with_key_refuses_unsigned_and_wrong_key_arms_with_the_key(tmp_path):
    key = tmp_path / "k"
    key.write_text(KEY.hex())
    dm, clock = gcs_daemon(signing__key_file=str(key))
    g = dm.links.gcs
    unsigned, wrong, good = (Sender(port_of(g)), Sender(port_of(g), 254, SigningState(bytes(32))),
                             Sender(port_of(g), 253, SigningState(KEY)))
    force_arm = M.MAVLink_command_long_message(1, 191, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 21196, 0, 0, 0, 0, 0)
    try:
        for s in (unsigned, wrong):
            s.send(hb())
            s.send(force_arm)
        assert serve_gcs_until(dm, 4) == 4, g.rx_errors
        assert not dm.safety.armed and g.clients == {}
        assert g.rx_errors.get("unsigned") == 2 and g.rx_errors.get("bad_signature") == 2, g.rx_errors
        good.send(hb())
        good.send(force_arm)
        assert serve_gcs_until(dm, 6) == 6, g.rx_errors
        assert dm.safety.armed and list(g.clients) == [good.addr]
        acks = [m for m in good.recv_all(1.0) if m.get_type() == "COMMAND_ACK"]
        assert len(acks) == 1 and acks[0].result == M.MAV_RESULT_ACCEPTED
        # the state file was written before acting: a restarted rtd refuses the replayed command
        import json
        saved = json.loads((tmp_path / "k.state.json").read_text())
        assert "0/253/190" in saved["gcs"]["streams"]
    finally:
        dm.close()
        for s in (unsigned, wrong, good):
            s.close()


def test_gcs_flood_costs_a_bounded_quota_per_control_period():
    from daemon.loop import GCS_PER_PERIOD
    dm, clock = gcs_daemon()
    g = dm.links.gcs
    s = Sender(port_of(g))
    try:
        for _ in range(3 * GCS_PER_PERIOD):
            s.send(hb())
        time.sleep(0.1)
        # many wake-ups within one period; each read costs >= 1 of the quota (a read is also bounded by a 2 ms
        # wall budget: on a loaded machine one reads fewer than READ_MAX), so the quota ends the reads
        for _ in range(2 * GCS_PER_PERIOD):
            if g in dm.readable_links():
                dm.service_links(False)
        assert g.rx_datagrams == GCS_PER_PERIOD and dm.readable_links() == [dm.links.vehicle]
        clock.t += dm.period                                  # next period: the quota is back
        assert g in dm.readable_links()
        for _ in range(2 * GCS_PER_PERIOD):
            if g in dm.readable_links():
                dm.service_links(False)
        assert g.rx_datagrams == 2 * GCS_PER_PERIOD and dm.readable_links() == [dm.links.vehicle]
    finally:
        dm.close()
        s.close()


def test_vehicle_backlog_is_shed_to_the_newest_on_the_wall_clock():
    """A wall-clock backlog sheds older ODOMETRY (the stream the newest supersedes) unparsed; every other
    message in it (parameters, heartbeats, acks of an autopilot) is still read; lockstep sheds nothing."""
    from daemon.loop import VEHICLE_KEEP
    from wire.mavlink import odometry
    dm, clock = gcs_daemon()
    v = dm.links.vehicle
    assert v.shed_ids == frozenset({M.MAVLINK_MSG_ID_ODOMETRY})
    s = Sender(port_of(v), sys_id=1)
    eta, nu = np.zeros(6), np.zeros(6)
    try:
        for k in range(100):
            s.send(odometry(1000 * (k + 1), eta, nu))
            if k % 10 == 0:
                s.send(M.MAVLink_named_value_int_message(k, b"seq", k))
        time.sleep(0.1)
        got = [m for _, m in v.read_peers(1024, 1.0, keep_last=VEHICLE_KEEP)]
        odo = [m.time_usec for m in got if m.get_type() == "ODOMETRY"]
        others = [m.value for m in got if m.get_type() == "NAMED_VALUE_INT"]
        assert others == list(range(0, 100, 10))                 # nothing but the odometry stream is shed
        assert odo[-1] == 100_000 and v.rx_shed == 100 - len(odo) and len(odo) <= VEHICLE_KEEP
        for k in range(20):
            s.send(odometry(200_000 + 1000 * k, eta, nu))
        time.sleep(0.1)
        n0, shed0 = v.rx_msgs, v.rx_shed
        for _ in range(20):                                    # lockstep: every message is read and judged
            if v.rx_msgs < n0 + 20:
                dm.service_links(True)
        assert v.rx_shed == shed0 and v.rx_msgs == n0 + 20
    finally:
        dm.close()
        s.close()


def test_set_message_interval_per_client_through_the_daemon():
    dm, clock = gcs_daemon()
    g = dm.links.gcs
    a, b = Sender(port_of(g)), Sender(port_of(g), sys_id=254)
    try:
        for s in (a, b):
            s.send(hb())
        assert serve_gcs_until(dm, 2) == 2
        a.send(M.MAVLink_command_long_message(1, 191, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                              M.MAVLINK_MSG_ID_NAMED_VALUE_FLOAT, -1, 0, 0, 0, 0, 0))
        assert serve_gcs_until(dm, 3) == 3
        ra, rb = [], []
        for _ in range(10):                                   # 1 s of telemetry at 10 Hz
            clock.t += 0.1
            dm.feed.service(clock())
            ra += a.recv_all(0.03)                            # drained per period: 10 periods overflow a
            rb += b.recv_all(0.03)                            # socket's receive buffer
        ra, rb = ra + a.recv_all(), rb + b.recv_all()
        acks = [m for m in ra if m.get_type() == "COMMAND_ACK"]
        assert [(m.command, m.result) for m in acks] == [(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAV_RESULT_ACCEPTED)]
        count = lambda msgs, t: sum(m.get_type() == t for m in msgs)          # noqa: E731
        assert count(ra, "NAMED_VALUE_FLOAT") == 0 and count(rb, "NAMED_VALUE_FLOAT") > 0
        funnels = lambda msgs: sum(telemetry.decode_funnel(m) is not None for m in msgs)     # noqa: E731 (RT_FUNNEL)
        assert 9 <= funnels(ra) <= 11 and 9 <= funnels(rb) <= 11
    finally:
        dm.close()
        a.close()
        b.close()
