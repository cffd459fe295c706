"""Unit tests of the daemon's safety fixes: internal errors in the tick, logging off the hot path, lost
stream links, odometry time base, backlogs, CAN link loss, config gaps.

Loopback sockets only, ephemeral ports, fake clocks, every loop bounded."""
from __future__ import annotations

import math

import numpy as np
import pytest

from wire import telemetry
from daemon.safety import Mode
from tests.unit.test_daemon_unit import ETA, FakeClock, build_daemon, feed, make_daemon
from wire.telemetry import Fault


class StatusCapture:
    """The STATUSTEXTs (severity, text) the daemon sent on its (recorded) vehicle link since creation."""

    def __init__(self, dm):
        self.link = dm.links.vehicle
        self.n0 = len(self.link.statustexts())

    @property
    def texts(self):
        return self.link.statustexts()[self.n0:]


def _active(dm, clock, k0=0, n=3):
    for k in range(k0, k0 + n):
        clock.t += 0.001
        feed(dm, clock, k)
    assert dm.safety.mode == Mode.ACTIVE


# ---- 1: any exception in the tick is a fail-safe -------------------------------------------------------------

@pytest.mark.parametrize("where", ["reset", "ticklog", "announce"])
def test_tick_exception_anywhere_is_failsafe_once(where, tmp_path):
    dm, clock, cap = make_daemon(log__path=str(tmp_path / "l.npz"))
    st = StatusCapture(dm)
    try:
        _active(dm, clock)
        n0 = len(cap.sent)
        if where == "reset":
            from tests.unit.test_daemon_unit import wire
            from wire.mavlink import command_long_arm
            for arm in (False, True):                 # disarm + arm: the law is reset before its next step
                dm.on_command(dm.links.vehicle, wire(command_long_arm(arm)))
            dm.ctrl.reset = lambda: 1 / 0
        elif where == "ticklog":
            def boom(*a):
                raise OSError("disk")
            dm.ticklog.append = boom
        else:
            def boom_send(m):                         # the STATUSTEXT of the tick's fail-safe event raises
                if m.get_type() == "STATUSTEXT":
                    raise RuntimeError("announce")
                return True
            dm.links.vehicle.send = boom_send
        for k in range(3, 8):
            clock.t += 0.001
            if where == "announce" and k == 3:
                # a tick that produces an event (stale -> failsafe) and whose announce raises
                clock.t += 1.0
                dm.watchdog_tick()
                continue
            feed(dm, clock, k)
        sent = cap.sent[n0:]
        # exactly one command per tick, never a live one after the failure
        assert len(sent) == 5
        assert dm.safety.mode == Mode.FAILSAFE
        if where != "announce":
            assert "internal error" in dm.safety.tripped.text
            assert dm.safety.tripped.code == Fault.INTERNAL
            assert dm.telemetry_values(clock())[telemetry.INDEX["fault"]] == Fault.INTERNAL
        live = [armed for _, _, armed in sent]
        first_fail = 0 if where in ("reset", "announce") else 1
        assert not any(live[first_fail:])
        assert all(not c.any() for c, _, _ in sent[first_fail:])
        # reported once per episode (one fail-safe STATUSTEXT), counted
        assert sum("FAILSAFE" in t for _, t in st.texts) <= 1
        assert dm.errors.total >= 1
    finally:
        dm.close()


def test_consecutive_tick_errors_reach_exit_1_despite_other_successes():
    dm, clock, cap = make_daemon()
    try:
        _active(dm, clock)
        dm.odom.fault = lambda now: 1 / 0
        for k in range(3, 3 + 100):
            clock.t += 0.001
            dm.iteration_guard(dm.periodic)           # successes of another part do not reset the count
            feed(dm, clock, k)
        assert dm.stopping and dm.exit_code == 1
        assert dm.errors.by_part["tick"] == 100
        assert all(not c.any() for c, _, _ in cap.sent[3:])
    finally:
        dm.close()


def test_periodic_exception_counted_no_neutral_interleaved():
    dm, clock, cap = make_daemon()
    st = StatusCapture(dm)
    try:
        _active(dm, clock)

        def bad():
            raise ValueError("telemetry")
        dm.feed.send = lambda now: bad()
        n0 = len(cap.sent)
        for k in range(3, 8):
            clock.t += 0.2                           # telemetry due every time
            dm.iteration_guard(dm.periodic)
            clock.t += 0.001
            feed(dm, clock, k)
        # only the ticks' (live) commands went out
        assert len(cap.sent) - n0 == 5 and all(a for _, _, a in cap.sent[n0:])
        assert dm.errors.by_part["periodic"] == 5 and dm.safety.mode == Mode.ACTIVE
        assert sum("internal error in periodic" in t for _, t in st.texts) == 1
    finally:
        dm.close()


# ---- 2: logging never blocks the loop ----------------------------------------------------------------------

def test_blocked_stderr_never_blocks_event_and_drops_are_counted():
    import logging
    import os
    import time

    from runtime import events
    root = logging.getLogger()
    saved = (list(root.handlers), root.level)
    r, w = os.pipe()                                   # nobody reads r: the pipe fills (64 KiB)
    stream = os.fdopen(w, "w", buffering=1)
    try:
        events.configure("kv", "info", stream=stream, queue_size=100)
        lst = events._listener
        lg = logging.getLogger("rtd")
        t0 = time.perf_counter()
        for i in range(5000):                          # ~1 MB of lines: far beyond the pipe
            events.event(lg, "failsafe", logging.WARNING, text="x" * 200, i=i)
        elapsed = time.perf_counter() - t0
        assert elapsed < 2.0                           # it would block forever when written synchronously
        assert events.dropped() > 0
        t1 = time.perf_counter()
        events.shutdown(timeout=0.2)                   # bounded even with stderr blocked
        assert time.perf_counter() - t1 < 1.0
    finally:
        os.close(r)                                    # unblocks the listener (EPIPE: ignored)
        try:
            lst.queue.put(None, timeout=2.0)
            lst._thread.join(2.0)
        except Exception:
            pass
        try:
            stream.close()
        except OSError:
            pass
        for h in list(root.handlers):
            root.removeHandler(h)
        for h in saved[0]:
            root.addHandler(h)
        root.setLevel(saved[1])


# ---- 3: a lost TCP peer: detected, no spin, reopened -----------------------------------------------------------

def test_tcp_peer_lost_detected_backoff_and_reopen():
    import socket
    import time

    from wire.mavlink import Link, wait_readable
    srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    srv.bind(("127.0.0.1", 0))
    srv.listen(4)
    port = srv.getsockname()[1]
    lk = Link(f"tcp:127.0.0.1:{port}", "t", 1, 191)
    try:
        peer, _ = srv.accept()
        peer.close()                                   # the peer goes away: EOF
        assert wait_readable([lk], 1.0)
        assert lk.read() == [] and not lk.up and "closed" in lk.down_reason and lk.losses == 1
        assert lk.link_change() == (False, lk.down_reason) and lk.link_change() is None
        # down: not selected (no busy loop), reads and writes fail cleanly
        t0 = time.perf_counter()
        assert not wait_readable([lk], 0.05)
        assert time.perf_counter() - t0 >= 0.04
        assert lk.read() == [] and lk.write(b"x") is False
        # reopen at most every reopen_interval_s
        lk.maintain()
        assert not lk.is_open                          # too early
        lk._next_reopen = time.monotonic() - 0.001
        for _ in range(50):                            # bounded: non-blocking connect completes on loopback
            lk.maintain()
            if lk.up:
                break
            time.sleep(0.01)
        assert lk.up and lk.reopens == 1 and lk.link_change() == (True, "")
        peer2, _ = srv.accept()
        from wire.mavlink import heartbeat
        assert lk.send(heartbeat(12, 8, 0, 0, 3))
        peer2.settimeout(1.0)
        assert peer2.recv(100)
        peer2.close()
    finally:
        lk.close()
        srv.close()


def test_daemon_reports_link_loss_once():
    import socket

    from wire.mavlink import wait_readable
    srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    srv.bind(("127.0.0.1", 0))
    srv.listen(4)
    dm, clock, cap = make_daemon(links__vehicle=f"tcp:127.0.0.1:{srv.getsockname()[1]}")
    st = StatusCapture(dm)
    try:
        peer, _ = srv.accept()
        peer.close()                                  # the vehicle's end of the stream goes away
        srv.close()                                   # (and stays away: no reopen succeeds)
        assert wait_readable(dm.links.all, 1.0)
        dm.service_links(False)                       # reads the EOF: the link is down
        for _ in range(3):
            dm.periodic()
        assert sum("link vehicle lost" in t for _, t in st.texts) == 1
        assert dm.counters()["links"]["vehicle"]["up"] is False
    finally:
        dm.close()
        srv.close()


# ---- 4: time_usec jumps and time base changes ----------------------------------------------------------------

def test_single_forward_time_jump_rejected_then_normal():
    dm, clock, cap = make_daemon()
    try:
        _active(dm, clock)
        from tests.unit.test_daemon_unit import odo
        m = odo(int(1e12))                               # one wild time_usec
        acc, ins = dm.on_odometry(m, clock())
        assert not acc and not ins and dm.odom.rejected["time"] == 1 and dm.odom.last_time_usec == 20000
        for k in range(3, 10):                           # later good messages are still accepted
            clock.t += 0.001
            assert feed(dm, clock, k)[0]
        assert dm.safety.mode == Mode.ACTIVE and dm.odom.time_base_changes == 0
    finally:
        dm.close()


@pytest.mark.parametrize("offset_s", [-50.0, 1e6])      # source clock restarted backwards / jumped forwards
def test_new_time_base_followed_after_confirm_with_failsafe_and_recovery(offset_s):
    from daemon.safety import TimeBaseTracker
    dm, clock, cap = make_daemon(safety__recovery_s=0.05)
    try:
        _active(dm, clock, k0=10000, n=10)
        base = 10010 + offset_s / 0.01
        got = []
        for j in range(TimeBaseTracker.CONFIRM):
            clock.t += 0.001
            got.append(feed(dm, clock, base + j)[0])
        assert got == [False] * (TimeBaseTracker.CONFIRM - 1) + [True]
        assert dm.odom.time_base_changes == 1 and dm.safety.mode == Mode.FAILSAFE
        assert "time base" in dm.safety.tripped.text and dm.safety.tripped.code == Fault.ODOM_INSANE
        for j in range(TimeBaseTracker.CONFIRM, TimeBaseTracker.CONFIRM + 10):
            clock.t += 0.001
            assert feed(dm, clock, base + j)[0]
        assert dm.safety.mode == Mode.ACTIVE             # recovered after recovery_s, law reset
    finally:
        dm.close()


def test_reset_counter_change_is_a_new_time_base():
    from daemon.safety import TimeBaseTracker
    dm, clock, cap = make_daemon()
    try:
        _active(dm, clock)
        got = []
        for k in range(TimeBaseTracker.CONFIRM):          # confirmed like a time jump (issue 15, item 11)
            clock.t += 0.001
            got.append(feed(dm, clock, k, reset_counter=1)[0])
        assert got == [False] * (TimeBaseTracker.CONFIRM - 1) + [True]
        assert dm.odom.time_base_changes == 1 and dm.safety.mode == Mode.FAILSAFE
    finally:
        dm.close()


def test_wall_clock_jump_allowance_grows_with_elapsed_wall_time():
    dm, clock, cap = make_daemon(loop__clock="wall")
    try:
        from tests.unit.test_daemon_unit import odo
        assert dm.on_odometry(odo(1_000_000), clock())[0]
        clock.t += 5.0                                   # a 5 s outage of the source: its clock moved on too
        assert dm.on_odometry(odo(6_000_000), clock())[0]
        assert not dm.on_odometry(odo(8_000_000), clock() + 0.01)[0]   # +2 s in 10 ms: implausible
    finally:
        dm.close()


# ---- 5: a backlog is drained and never fresh ------------------------------------------------------------------

def test_link_read_drains_more_than_64_datagrams():
    import socket

    from wire.mavlink import Link, heartbeat, new_mav
    lk = Link("udpin:127.0.0.1:0", "t", 1, 191)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        mav = new_mav(1, 197)
        port = int(lk.local_address.rsplit(":", 1)[1])
        for _ in range(300):
            tx.sendto(heartbeat(12, 8, 0, 0, 3).pack(mav), ("127.0.0.1", port))
        import time
        time.sleep(0.05)
        first = lk.read(budget_s=1.0)                  # bounded by time (here generous), not by 64 datagrams
        assert len(first) == 300
    finally:
        tx.close()
        lk.close()


def _wall_feed(dm, clock, k, rx=None, backlog=False):
    from tests.unit.test_daemon_unit import odo
    acc, _ = dm.on_odometry(odo(int(round(k * 1e4))), clock() if rx is None else rx, backlog)
    return acc


def test_backlog_after_a_stall_is_stale_not_fresh():
    dm, clock, cap = make_daemon(loop__clock="wall", arming__auto_arm=True, arming__arm_healthy_s=0.0)
    try:
        for k in range(60):                            # 10 ms odometry, 10 ms ticks
            clock.t += 0.01
            assert _wall_feed(dm, clock, k)
            dm.tick_wall(clock())
        assert dm.safety.mode == Mode.ACTIVE and cap.sent[-1][2]
        clock.t += 1.5                                 # the daemon stalled 1.5 s: 150 messages queued
        for k in range(60, 210):
            assert _wall_feed(dm, clock, k, backlog=True)   # all received in one read; the source kept sending
        dm.tick_wall(clock())
        assert dm.safety.mode == Mode.ACTIVE           # the newest of them is ~0 s old: fresh
        # now a stall where the queue holds only old messages (the source stopped 1 s before the end)
        clock.t += 1.5
        for k in range(210, 260):                      # 0.5 s of source time, all > 1 s old at receipt
            assert _wall_feed(dm, clock, k, backlog=True)
        dm.tick_wall(clock())
        assert dm.safety.mode == Mode.FAILSAFE and dm.safety.tripped.code == Fault.ODOM_STALE
        assert dm.odom.backlog_corrections > 0 and not cap.sent[-1][2]
    finally:
        dm.close()


def test_constant_offset_change_is_rebased_not_stale_forever():
    dm, clock, cap = make_daemon(loop__clock="wall")
    try:
        for k in range(20):
            clock.t += 0.01
            assert _wall_feed(dm, clock, k)
        clock.t += 0.5                                 # from now on every message arrives 0.5 s "late"
        for k in range(20, 20 + 200):
            clock.t += 0.01
            assert _wall_feed(dm, clock, k, backlog=True)
        assert dm.odom.offset_rebases == 1
        assert clock() - dm.odom.last_rx < 0.01 + 1e-9      # fresh again after the rebase
    finally:
        dm.close()


# ---- 6: output = "can" alone: link loss is always a fail-safe; send exceptions counted and reported ------------

def test_can_only_output_link_loss_is_failsafe_and_recovery_waits(monkeypatch):
    import os

    from daemon.config import config_from_dict
    from wire.mavlink import odometry
    pytest.importorskip("can")
    cfg = config_from_dict({
        "vehicle": "odin", "output": "can",
        "links": {"vehicle": "udpout:127.0.0.1:9", "gcs": ""},
        "loop": {"clock": "lockstep"}, "arming": {"auto_arm": True, "arm_healthy_s": 0.0},
        "safety": {"freshness_timeout_s": 5.0, "recovery_s": 0.05},
        "reference": {"type": "paper_dubins", "frame": "paper", "z_d": -2.0},
        "can": {"interface": "virtual", "channel": f"rt-safety-{os.getpid()}",
                "failsafe_on_link_loss": False, "reopen_interval_s": 60.0},
    })
    d = build_daemon(cfg)
    (can_out,) = d.outputs
    st = StatusCapture(d)
    eta, nu = np.array([1.0, 1.0, 1.4, 0.17, 0.17, -0.35]), np.zeros(6)
    k = [0]

    def tick():
        t_us = k[0] * 10000
        k[0] += 1
        assert d.on_odometry(odometry(t_us, eta, nu), d.clock(), tick=True)[0]
        d.periodic()

    try:
        for _ in range(3):
            tick()
        assert d.safety.mode == Mode.ACTIVE
        can_out.dev.bus.raw.shutdown()
        tick()
        tick()
        assert not can_out.link_ok and d.safety.mode == Mode.FAILSAFE and d.safety.tripped.text == "CAN link lost"
        assert d.safety.tripped.code == Fault.CAN_LINK and any("CAN link lost" in t for _, t in st.texts)
        # the link comes back: the law waits recovery_s of health (0.05 s = 5 ticks), not at once
        monkeypatch.setattr(type(can_out), "link_ok", property(lambda self: True))
        modes = []
        for _ in range(8):
            tick()
            modes.append(d.safety.mode)
        assert modes[0] == Mode.FAILSAFE and modes[-1] == Mode.ACTIVE
    finally:
        d.close()


def test_can_send_exception_counted_and_reported_once():
    from daemon.outputs import CanOutput
    from tests.unit.test_can_output import FakeDev
    dev = FakeDev()
    o = CanOutput(dev)
    dm, clock, cap = make_daemon()
    dm.close()
    dm = build_daemon(dm.cfg, clock, [o])
    st = StatusCapture(dm)
    try:
        dev.raise_on_send = True
        for _ in range(3):
            assert o.send(np.zeros(3), 0, False) is False
            dm.outputs.check_can(dm.links.statustext)
        assert o.send_errors == 3 and o.counters()["send_errors"] == 3
        assert sum("CAN send error" in t for _, t in st.texts) == 1
    finally:
        dm.close()


# ---- 7: configuration gaps --------------------------------------------------------------------------------------

@pytest.mark.parametrize("key, value, named", [
    ("reference.z_d", math.nan, "reference.z_d"),
    ("boundaries.rho_01", math.inf, "boundaries.rho_01"),
    ("safety.max_speed_m_s", math.nan, "safety.max_speed_m_s"),
    ("safety.freshness_timeout_s", 6.0, "safety.freshness_timeout_s"),
    ("safety.recovery_s", 0.0, "safety.recovery_s"),
    ("safety.max_time_jump_s", 0.0, "safety.max_time_jump_s"),
    ("log.segment_rows", 1, "log.segment_rows"),
    ("controller.a.no_such_gain", 1.0, "controller.a.no_such_gain"),     # a table of a law not selected
])
def test_config_rejects_gaps(key, value, named):
    from daemon.config import config_from_dict
    from tests.unit.test_daemon_unit import base_config, with_key
    from vehicle.params import ConfigError
    with pytest.raises(ConfigError) as ei:
        config_from_dict(with_key(base_config(), key, value))
    assert str(ei.value).startswith(named), str(ei.value)


def test_reference_string_number_rejected():
    from daemon.config import config_from_dict
    from tests.unit.test_daemon_unit import base_config
    from vehicle.params import ConfigError
    d = base_config()
    d["reference"] = {"type": "waypoints", "points": [[0, 0, 1], [10, 0, 1]], "speed": "0.5"}
    with pytest.raises(ConfigError, match=r"^reference\.speed"):
        config_from_dict(d)


def test_service_links_flags_a_batch_as_backlog():
    import socket
    import time

    from tests.unit.test_daemon_unit import odometry, ETA as E, NU
    from wire.mavlink import new_mav
    dm, clock, cap = make_daemon(loop__clock="wall")
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    seen = []
    real = dm.odom.on_message
    dm.odom.on_message = lambda m, rx, backlog=False: (seen.append(backlog), real(m, rx, backlog))[1]
    try:
        mav = new_mav(1, 197)
        port = int(dm.links.vehicle.local_address.rsplit(":", 1)[1])
        for k in range(3):
            tx.sendto(odometry(k * 10000, E, NU).pack(mav), ("127.0.0.1", port))
        time.sleep(0.05)
        dm.service_links(False)
        assert seen == [True, True, True]
    finally:
        tx.close()
        dm.close()
