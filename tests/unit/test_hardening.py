"""Issue 15 (hardening), the in-process items: broken configuration files (6), bad ODOMETRY followed by a
good one (8), a changed / flapping reset_counter (11), lockstep answers and receipt times (12).

The real `Daemon` and `OdometryInput` on loopback sockets with a fake clock; no processes, loops bounded."""
from __future__ import annotations

import numpy as np
import pytest

from daemon.main import main as rtd_main
from daemon.safety import Mode, TimeBaseTracker
from tests.unit.test_daemon_unit import ETA, NU, SITL_TOML, feed, make_daemon, odo
from wire.telemetry import Fault

FAST = np.array([10.0, 0.0, 0.0, 0.0, 0.0, 0.0])        # beyond max_speed_m_s: insane (limits)


# ---- 6: configuration files that are no UTF-8 TOML ---------------------------------------------------------

BROKEN = {
    "utf16_bom": "vehicle = \"odin\"\n".encode("utf-16"),
    "utf16_le_no_bom": "vehicle = \"odin\"\n".encode("utf-16-le"),
    "latin1": "# Düse\nvehicle = \"odin\"\n".encode("latin-1"),
    "binary": bytes(range(256)) * 4,
    "nested_arrays": ("a = " + "[" * 5000 + "]" * 5000 + "\n").encode(),
    "nested_inline_tables": ("a = " + "{b = " * 3000 + "1" + "}" * 3000 + "\n").encode(),
    "nested_dotted_tables": ("[" + ".".join(["t"] * 40) + "]\nx = 1\n").encode(),
    "huge": SITL_TOML.read_bytes() + b"# " + b"x" * (2 << 20) + b"\n",
}


@pytest.mark.parametrize("name", sorted(BROKEN))
def test_broken_config_file_is_one_line_and_exit_2(name, tmp_path, capsys):
    p = tmp_path / "rtd.toml"
    p.write_bytes(BROKEN[name])
    assert rtd_main(["--config", str(p), "--check"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("rtd: configuration error: config ") and err.count("\n") == 1, err
    assert "Traceback" not in err


def test_utf8_bom_is_accepted(tmp_path, capsys):
    p = tmp_path / "rtd.toml"
    p.write_bytes(b"\xef\xbb\xbf" + SITL_TOML.read_bytes())
    assert rtd_main(["--config", str(p), "--check"]) == 0


# ---- 8: N insane ODOMETRY in a window trip the fail-safe, even with a sane one after them --------------------

def _wall(**over):
    dm, clock, cap = make_daemon(loop__clock="wall", **over)
    return dm, clock, cap


def _msg(dm, clock, k, nu=NU):
    clock.t += 0.001
    return dm.on_odometry(odo(int(k * 10_000), ETA, nu), clock())


def _wall_tick(dm, clock):
    clock.t += 0.001
    dm.tick_wall(clock())


def _active_wall(dm, clock):
    for k in range(3):
        _msg(dm, clock, k)
        _wall_tick(dm, clock)
    assert dm.safety.mode == Mode.ACTIVE


def test_insane_then_sane_before_the_tick_trips():
    dm, clock, cap = _wall()
    try:
        _active_wall(dm, clock)
        assert _msg(dm, clock, 3, FAST) == (False, True)
        assert _msg(dm, clock, 4) == (True, False)         # healthy one 1 ms later, before the tick
        _wall_tick(dm, clock)
        assert dm.safety.mode == Mode.FAILSAFE
        assert dm.safety.tripped.code == Fault.ODOM_INSANE and "limits" in dm.safety.tripped.text
        assert not cap.sent[-1][2]                          # that very tick sent neutral
        assert dm.odom.insane_trips == 1
    finally:
        dm.close()


def test_insane_window_count_and_expiry():
    dm, clock, cap = _wall(safety__insane_trip_count=3, safety__insane_window_s=0.5, safety__recovery_s=0.05)
    try:
        _active_wall(dm, clock)
        k = 3
        for _ in range(2):                                  # 2 of 3 in the window, each followed by a sane one
            _msg(dm, clock, k, FAST)
            _msg(dm, clock, k + 1)
            _wall_tick(dm, clock)
            k += 2
        assert dm.safety.mode == Mode.ACTIVE and dm.odom.insane_trips == 0
        clock.t += 0.6                                      # those two leave the window
        for _ in range(2):
            _msg(dm, clock, k, FAST)
            _msg(dm, clock, k + 1)
            _wall_tick(dm, clock)
            k += 2
        assert dm.safety.mode == Mode.ACTIVE
        _msg(dm, clock, k, FAST)                            # the third within 0.5 s
        _msg(dm, clock, k + 1)
        _wall_tick(dm, clock)
        assert dm.safety.mode == Mode.FAILSAFE and dm.odom.insane_trips == 1
    finally:
        dm.close()


def test_insane_window_keys_validated():
    from daemon.config import config_from_dict
    from tests.unit.test_daemon_unit import base_config, with_key
    from vehicle.params import ConfigError
    for key, val in (("safety.insane_trip_count", 0), ("safety.insane_window_s", 0.0),
                     ("safety.time_base_confirm", 1), ("safety.insane_trip_count", 1.5)):
        with pytest.raises(ConfigError, match=key):
            config_from_dict(with_key(base_config(), key, val))


# ---- 11: a changed reset_counter needs confirmation; flapping is rejected and counted -------------------------

def test_flapping_reset_counter_is_rejected_and_counted_no_failsafe():
    dm, clock, cap = make_daemon(arming__failsafe_disarms=True)
    try:
        for k in range(3):
            clock.t += 0.001
            feed(dm, clock, k)
        assert dm.safety.mode == Mode.ACTIVE
        n = 200                                              # 2 s at 100 Hz, reset_counter 0/1/0/1...
        modes = []
        for k in range(3, 3 + n):
            clock.t += 0.001
            feed(dm, clock, k, reset_counter=k % 2)
            modes.append(dm.safety.mode)
        assert dm.odom.time_base_changes == 0
        assert set(modes) == {Mode.ACTIVE}                   # no neutral, no disarm
        assert dm.odom.reset_counter_rejected == n // 2 and dm.odom.rejected["time"] == n // 2
        assert dm.safety.failsafe_count == 0
    finally:
        dm.close()


def test_single_changed_reset_counter_then_old_one_again():
    dm, clock, cap = make_daemon()
    try:
        for k in range(3):
            clock.t += 0.001
            feed(dm, clock, k)
        clock.t += 0.001
        assert feed(dm, clock, 3, reset_counter=7) == (False, False)
        for k in range(4, 10):
            clock.t += 0.001
            assert feed(dm, clock, k)[0]
        assert dm.odom.time_base_changes == 0 and dm.safety.mode == Mode.ACTIVE
    finally:
        dm.close()


def test_time_base_confirm_is_configurable():
    dm, clock, cap = make_daemon(safety__time_base_confirm=2)
    try:
        for k in range(3):
            clock.t += 0.001
            feed(dm, clock, k)
        got = []
        for k in range(2):
            clock.t += 0.001
            got.append(feed(dm, clock, k, reset_counter=1)[0])
        assert got == [False, True] and dm.odom.time_base_changes == 1
    finally:
        dm.close()


# ---- 12: lockstep answers to time-rejected odometry; a receipt time per message of a read -----------------------

@pytest.mark.parametrize("what", ["duplicate", "older", "jump", "reset_candidate"])
def test_lockstep_time_rejected_odometry_is_answered_neutral(what):
    dm, clock, cap = make_daemon()
    try:
        for k in range(5):
            clock.t += 0.001
            feed(dm, clock, k)
        assert dm.safety.mode == Mode.ACTIVE and cap.sent[-1][2]
        n0 = len(cap.sent)
        t_us = {"duplicate": 40_000, "older": 10_000, "jump": int(1e12), "reset_candidate": 50_000}[what]
        m = odo(t_us, reset_counter=1 if what == "reset_candidate" else 0)
        clock.t += 0.001
        assert dm.on_odometry(m, clock(), tick=True) == (False, False)
        assert len(cap.sent) == n0 + 1                       # answered once
        cmd, usec, live = cap.sent[-1]
        assert usec == t_us and not live and not cmd.any()
        assert dm.counters()["time_rejected_answers"] == 1
        assert dm.safety.mode == Mode.ACTIVE                 # no fault: the next good one runs the law
        clock.t += 0.001
        feed(dm, clock, 5)
        assert cap.sent[-1][2] and cap.sent[-1][1] == 50_000
    finally:
        dm.close()


def test_each_message_of_a_read_gets_its_own_receipt_time():
    dm, clock, cap = make_daemon(loop__clock="wall")
    try:
        msgs = [odo(10_000 * (k + 1)) for k in range(4)]
        t0 = clock.t

        def slow_read(*a, **kw):                             # the read itself takes 4 ms of the clock
            clock.t += 0.004
            return [(None, m) for m in msgs]
        dm.links.vehicle.read_peers = slow_read
        seen = []
        judge = dm.odom.on_message
        dm.odom.on_message = lambda m, rx, backlog=False: (seen.append(rx), judge(m, rx, backlog))[1]
        dm.service_links(False)
        assert seen == pytest.approx([t0 + 0.001, t0 + 0.002, t0 + 0.003, t0 + 0.004])
    finally:
        dm.close()


# ---- 4 (in process): the event writer takes no lock, plain lines keep the stream's format -----------------------

@pytest.mark.parametrize("fmt", ["kv", "json"])
def test_event_writer_has_no_lock_and_plain_lines(fmt):
    import io
    import json
    import logging

    from runtime import events
    root = logging.getLogger()
    saved = (list(root.handlers), root.level)
    buf = io.StringIO()
    try:
        events.configure(fmt, "info", stream=buf)
        writer = events._listener.handlers[0]
        assert writer.lock is None                    # nothing interpreter shutdown could wait on
        events.event(logging.getLogger("rtd"), "started", clock="wall")
        events.line("rtd: configuration error: x: y")
        assert events.shutdown(2.0)
        out = buf.getvalue().splitlines()
        assert len(out) == 2
        if fmt == "json":
            assert json.loads(out[1])["text"] == "rtd: configuration error: x: y"
        else:
            assert out[1] == "rtd: configuration error: x: y" and "event=started" in out[0]
    finally:
        events.shutdown(0.5)
        for h in list(root.handlers):
            root.removeHandler(h)
        for h in saved[0]:
            root.addHandler(h)
        root.setLevel(saved[1])
