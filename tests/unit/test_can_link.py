"""CAN link hardening (issue 15, items 1-3): what takes the link down and what does not, what NodeStatus says,
and the SITL's emulated slcan bus shared by several hosts.

* a malformed adapter line is a parse error: counted, skipped, the link kept (no reopen, no fail-safe);
* a pyserial write timeout whose bytes went out, and a slow reader, are not link loss (no write deadline); a
  reader that takes nothing for ``write_stall_s`` is;
* ESCs that fall silent (once heard) take the link down, a late poll with their status waiting does not;
* NodeStatus / ArmingStatus follow rtd's safety state (`daemon.outputs.node_state`);
* a frame one host writes to `SlcanServer` reaches every other open host and the ESC emulation.

Everything on 127.0.0.1, every loop bounded in count and time.
"""
from __future__ import annotations

import socket
import threading
import time

import can
import dronecan
import numpy as np
import pytest
import serial

from daemon.output_set import OutputSet
from daemon.outputs import CanOutput, node_state
from daemon.safety import Mode
from sitl.can_esc import EmulatedEscs
from sitl.slcan_server import SlcanServer, parse_frame_line
from wire.dronecan import (ARMING_STATUS_DTID, HEALTH_CRITICAL, HEALTH_ERROR, HEALTH_OK, HEALTH_WARNING,
                           MODE_MAINTENANCE, MODE_OPERATIONAL, NODE_STATUS_DTID, RAW_COMMAND_DTID, DroneCanOutput)
from wire.telemetry import Fault

OUR_NODE = 10

#: six lines a faulty adapter (or line noise) may produce; python-can 4.6.1 fails on each differently
MALFORMED = [
    b"T1234\r",                      # short extended frame: IndexError
    b"TZZZZZZZZ8\r",                 # id not hex: ValueError
    b"T0000000A2ZZXX\r",             # data not hex: ValueError
    b"t1\r",                         # short standard frame: IndexError
    b"T\xff\xfe0000001\r",           # not ASCII: CanOperationError from UnicodeDecodeError (line stays buffered)
    b"D0000000AX\r",                 # FD dlc not hex: ValueError
]


def wait_until(pred, timeout_s, step=None, sleep_s=0.002):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if step is not None:
            step()
        if pred():
            return True
        time.sleep(sleep_s)
    return pred()


def slcan_kwargs(server_or_port) -> dict:
    port = server_or_port if isinstance(server_or_port, int) else server_or_port.port
    return {"interface": "slcan", "channel": f"socket://127.0.0.1:{port}", "bitrate": 1000000,
            "sleep_after_open": 0}


def decode(msgs):
    tm = dronecan.transport.TransferManager()
    out = []
    for m in msgs:
        frames = tm.receive_frame(dronecan.transport.Frame(m.arbitration_id, bytes(m.data)))
        if frames:
            t = dronecan.transport.Transfer()
            t.from_frames(frames)
            out.append(t)
    return out


@pytest.fixture
def server():
    s = SlcanServer(port=0).start()
    yield s
    s.stop()


# ---------------------------------------------------------------- item 1: malformed lines


def test_six_malformed_adapter_lines_are_counted_and_skipped_link_kept_no_neutral_hold(server):
    dev = DroneCanOutput(slcan_kwargs(server), node_id=OUR_NODE, n_thrusters=4, background_reopen=False)
    co = CanOutput(dev)
    outs = OutputSet([co], can_only=True)            # CAN the only output: a lost link would hold neutral
    escs = EmulatedEscs(4, node_id=60, status_rate_hz=50.0)
    try:
        assert server.wait_open(2.0) and dev.link_ok
        link_seen = []
        t0 = time.monotonic()
        for k, line in enumerate(MALFORMED):
            for m in escs.status_frames(t0 + 0.02 * (k + 1)):        # a good status before each bad line
                assert server.send(m)
            assert server.send_raw(line) == 1
            rx0 = dev.status_rx
            assert wait_until(lambda: dev.status_rx > rx0 and dev.bus.parse_errors == k + 1, 2.0,
                              step=lambda: (dev.poll(), link_seen.append(co.link_ok)))
            assert dev.send_commands(np.full(4, 0.25))              # commands keep going out
            link_seen.append(co.link_ok and outs.link_fault() is None)
        for m in escs.status_frames(t0 + 1.0):                      # and a status after the last bad line
            server.send(m)
        rx0 = dev.status_rx
        assert wait_until(lambda: dev.status_rx > rx0, 2.0, step=dev.poll)
        c = dev.counters()
        assert c["parse_errors"] == 6 and c["bus_errors"] == 0 and c["reopens"] == 0
        assert all(link_seen) and co.link_change() is None and outs.link_fault() is None
        assert server.connections == 1 and server.disconnects == 0        # never reopened the adapter
        assert dev.bus.last_parse_error.startswith("ValueError")         # the last one: FD dlc not hex
    finally:
        dev.close()


# ---------------------------------------------------------------- item 2: no write deadline


class slcanBus:  # noqa: N801  (named as python-can's class: CanBus takes the serial-line path for it)
    """A python-can slcan bus as CanBus sees it, on a given port."""

    def __init__(self, port):
        self.serialPortOrig = port
        self._queue = None

    def recv(self, timeout=None):
        return None

    def shutdown(self):
        pass


class TimeoutButDeliversPort:
    """pyserial under CPU load: the bytes went out, then ``write`` raises ``SerialTimeoutException`` because the
    writing thread was descheduled past its write timeout."""

    def __init__(self):
        self.write_timeout = None
        self.delivered = bytearray()
        self.in_waiting = 0

    def write(self, data):
        self.delivered.extend(data)
        raise serial.SerialTimeoutException("Write timeout")

    def flush(self):
        pass


def test_a_write_timeout_whose_bytes_went_out_is_not_link_loss():
    port = TimeoutButDeliversPort()
    dev = DroneCanOutput(bus=slcanBus(port), node_id=OUR_NODE, n_thrusters=8)
    for k in range(100):
        assert dev.send_commands(np.full(8, 0.1 * (k % 10)))
        assert dev.link_ok
    assert dev.tick(0.0) and dev.link_ok
    c = dev.counters()
    assert c["write_timeouts"] == 101 and c["bus_errors"] == 0 and c["send_failures"] == 0
    lines = bytes(port.delivered).split(b"\r")[:-1]
    assert len(lines) == 100 * 3 + 1
    transfers = decode([parse_frame_line(ln.decode()) for ln in lines])
    assert [t.data_type_id for t in transfers] == [RAW_COMMAND_DTID] * 100 + [NODE_STATUS_DTID]


class SlowReader:
    """A TCP peer standing in for an adapter on a loaded USB link: takes ``chunk`` bytes every ``every_s``."""

    def __init__(self, chunk=64, every_s=0.005):
        self.ls = socket.socket()
        self.ls.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        self.ls.bind(("127.0.0.1", 0))
        self.ls.listen(1)
        self.port = self.ls.getsockname()[1]
        self.chunk, self.every_s = chunk, every_s
        self.data = bytearray()
        self.paused = threading.Event()
        self.fast = threading.Event()
        self.stop = threading.Event()
        self.th = threading.Thread(target=self._run, daemon=True)
        self.th.start()

    def _run(self):
        self.ls.settimeout(5.0)
        try:
            c, _ = self.ls.accept()
        except OSError:
            return
        c.settimeout(0.05)
        with c:
            for _ in range(100000):
                if self.stop.is_set():
                    return
                if self.paused.is_set():
                    time.sleep(0.005)
                    continue
                try:
                    d = c.recv(65536 if self.fast.is_set() else self.chunk)
                except socket.timeout:
                    continue
                except OSError:
                    return
                if not d:
                    return
                self.data.extend(d)
                if not self.fast.is_set():
                    time.sleep(self.every_s)

    def close(self):
        self.stop.set()
        self.th.join(2.0)
        self.ls.close()


def small_send_buffer(dev):
    sock = dev.bus.raw.serialPortOrig.port._socket      # pyserial socket:// under the read-ahead wrapper
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4096)


def test_a_slow_reader_is_not_link_loss_and_gets_only_whole_transfers():
    rd = SlowReader()
    dev = DroneCanOutput(slcan_kwargs(rd.port), node_id=OUR_NODE, n_thrusters=8, background_reopen=False)
    try:
        assert dev.link_ok
        small_send_buffer(dev)
        sent = 0
        t_end = time.monotonic() + 1.0
        for k in range(2000):                         # ~80 kB/s offered, ~13 kB/s taken
            if time.monotonic() > t_end:
                break
            if dev.send_commands(np.full(8, (k % 21 - 10) / 10)):
                sent += 1
            list(dev.bus.received(10, 0.001))
            assert dev.link_ok, dev.link_reason
            time.sleep(0.001)
        c = dev.counters()
        assert c["tx_dropped"] > 0 and c["bus_errors"] == 0 and c["reopens"] == 0      # the reader was slow
        rd.fast.set()
        assert wait_until(lambda: dev.bus.tx_backlog == 0, 2.0, step=lambda: list(dev.bus.received(1, 0.001)))
        assert wait_until(lambda: rd.data.count(b"\rT") >= 3 * sent - 1, 2.0)
        lines = [ln for ln in bytes(rd.data).split(b"\r")[:-1] if ln[:1] not in (b"C", b"S", b"O", b"")]
        transfers = decode([parse_frame_line(ln.decode()) for ln in lines])  # every line whole, every CRC right
        assert len(transfers) == sent and all(t.data_type_id == RAW_COMMAND_DTID for t in transfers)
        print(f"slow reader: {sent} transfers sent whole, {c['tx_dropped']} dropped behind the backlog, "
              f"0 link losses")
    finally:
        dev.close()
        rd.close()


def test_a_reader_that_takes_nothing_for_write_stall_s_is_link_loss():
    rd = SlowReader()
    dev = DroneCanOutput(slcan_kwargs(rd.port), node_id=OUR_NODE, n_thrusters=8, background_reopen=False,
                         write_stall_s=0.2)
    try:
        small_send_buffer(dev)
        rd.paused.set()
        lost_at = None
        t0 = time.monotonic()
        for _ in range(3000):
            if time.monotonic() - t0 > 2.0:
                break
            dev.send_commands(np.full(8, 0.5))
            if not dev.link_ok:
                lost_at = time.monotonic() - t0
                break
            time.sleep(0.002)
        assert lost_at is not None and dev.link_reason.startswith("write stalled")
        assert dev.counters()["tx_dropped"] > 0
    finally:
        rd.paused.clear()
        dev.close()
        rd.close()


# ---------------------------------------------------------------- silence of the ESCs


def test_silent_escs_take_the_link_down_a_late_poll_with_status_waiting_does_not():
    a = can.Bus(interface="virtual", channel="w2can-silence", receive_own_messages=False)
    b = can.Bus(interface="virtual", channel="w2can-silence", receive_own_messages=False)
    dev = DroneCanOutput(bus=a, node_id=OUR_NODE, n_thrusters=2, silence_timeout_s=0.5,
                         max_poll_s=2.0)                    # each poll reads all: a loaded CI must not cut it
    escs = EmulatedEscs(2, node_id=60, status_rate_hz=20.0)
    try:
        dev.poll(100.0)
        assert dev.link_ok                                  # nothing heard yet: not judged
        for m in escs.status_frames(100.0) + escs.status_frames(100.05):
            b.send(m)
        dev.poll(100.1)
        assert dev.status_rx >= 2 and dev.link_ok
        dev.poll(100.5)
        assert dev.link_ok                                  # within the timeout
        # the loop was stalled for 2 s but the ESCs kept talking: their frames wait on the bus
        for m in escs.status_frames(101.0):
            b.send(m)
        dev.poll(102.6)
        assert dev.link_ok
        dev.poll(103.2)                                     # then nothing for 0.6 s, input read up
        assert not dev.link_ok and dev.link_reason == "no ESC status for 0.5 s"
        co = CanOutput(dev)
        assert co.link_change() == (False, "no ESC status for 0.5 s")
        for m in escs.status_frames(103.3):
            b.send(m)
        dev.poll(103.3)
        assert dev.link_ok and co.link_change() == (True, "")
    finally:
        dev.close()
        a.shutdown()
        b.shutdown()


def test_silence_timeout_key_defaults_to_status_timeout_zero_disables_errors_name_the_key():
    from vehicle.params import ConfigError
    from wire.dronecan import parse_can_table
    base = {"interface": "virtual", "channel": "x"}
    assert parse_can_table(dict(base, status_timeout_s=0.7), 2).silence_timeout == 0.7
    assert parse_can_table(dict(base, silence_timeout_s=2.0), 2).silence_timeout == 2.0
    assert parse_can_table(dict(base, silence_timeout_s=0), 2).silence_timeout is None
    with pytest.raises(ConfigError, match="can.silence_timeout_s"):
        parse_can_table(dict(base, silence_timeout_s=-1.0), 2)


# ---------------------------------------------------------------- item 3: NodeStatus tells the truth


def test_node_state_mapping():
    vs = lambda m, f: (int(m) << 8) | int(f)    # noqa: E731
    assert node_state(Mode.ACTIVE, Fault.NONE) == (HEALTH_OK, MODE_OPERATIONAL, vs(Mode.ACTIVE, 0))
    assert node_state(Mode.ACTIVE, Fault.NONE, esc_warning=True)[0] == HEALTH_WARNING
    for f in (Fault.ODOM_MISSING, Fault.ODOM_STALE, Fault.ODOM_INSANE, Fault.CAN_LINK, Fault.NOT_HEALTHY):
        assert node_state(Mode.FAILSAFE, f) == (HEALTH_ERROR, MODE_OPERATIONAL, vs(Mode.FAILSAFE, f))
    for f in (Fault.LAW, Fault.INTERNAL):
        assert node_state(Mode.FAILSAFE, f)[0] == HEALTH_CRITICAL
    assert node_state(Mode.DISARMED, Fault.NONE) == (HEALTH_OK, MODE_MAINTENANCE, 0)
    assert node_state(Mode.DISARMED, Fault.ODOM_STALE) == (HEALTH_WARNING, MODE_MAINTENANCE, 2)


class ListBus:
    def __init__(self):
        self.sent = []

    def send(self, msg, timeout=None):
        self.sent.append(msg)

    def recv(self, timeout=None):
        return None

    def shutdown(self):
        pass


def test_can_output_reports_failsafe_on_the_bus_at_once_with_the_reason():
    bus = ListBus()
    t = [50.0]
    dev = DroneCanOutput(bus=bus, node_id=OUR_NODE, n_thrusters=4, clock=lambda: t[0])
    co = CanOutput(dev)
    co.report_state(Mode.ACTIVE, Fault.NONE, True)
    co.service(t[0])
    t[0] = 50.3
    co.report_state(Mode.FAILSAFE, Fault.ODOM_STALE, True)    # the tick tripped: neutral from now on
    co.service(t[0])
    t[0] = 50.4
    co.report_state(Mode.DISARMED, Fault.NONE, False)
    co.service(t[0])
    got = [(x.data_type_id, x.payload.health, x.payload.mode, x.payload.vendor_specific_status_code)
           if x.data_type_id == NODE_STATUS_DTID else (x.data_type_id, x.payload.status) for x in decode(bus.sent)]
    assert got == [(NODE_STATUS_DTID, HEALTH_OK, MODE_OPERATIONAL, 0x0100), (ARMING_STATUS_DTID, 255),
                   (NODE_STATUS_DTID, HEALTH_ERROR, MODE_OPERATIONAL, 0x0202), (ARMING_STATUS_DTID, 255),
                   (NODE_STATUS_DTID, HEALTH_OK, MODE_MAINTENANCE, 0x0000), (ARMING_STATUS_DTID, 0)]


# ---------------------------------------------------------------- the emulated bus carries frames to every host


def test_slcan_server_is_a_bus_every_host_and_the_escs_see_each_others_frames(server):
    kw = slcan_kwargs(server)
    a = can.Bus(**kw)
    b = can.Bus(**kw)
    c = can.Bus(interface="slcan", channel=server.url, sleep_after_open=0, listen_only=True)
    try:
        assert server.wait_open(2.0, clients=3) and server.clients == 3
        m_a = can.Message(arbitration_id=0x0804060A, is_extended_id=True, data=b"\x01\x02\xc0")
        a.send(m_a)
        for bus in (b, c):                                      # both other hosts, listen-only included
            got = None
            for _ in range(100):
                got = bus.recv(0.05)
                if got is not None:
                    break
            assert got is not None and (got.arbitration_id, bytes(got.data)) == (m_a.arbitration_id, m_a.data)
        assert server.recv(1.0).arbitration_id == m_a.arbitration_id       # the ESC emulation's node too
        assert a.recv(0.1) is None                                          # not echoed to the sender
        m_esc = can.Message(arbitration_id=0x10040A3C, is_extended_id=True, data=b"\x05\xc1")
        assert server.send(m_esc)
        for bus in (a, b, c):
            got = None
            for _ in range(100):
                got = bus.recv(0.05)
                if got is not None:
                    break
            assert got is not None and got.arbitration_id == m_esc.arbitration_id
        assert server.frames_between_clients == 2 and server.frames_to_client == 1
    finally:
        for bus in (a, b, c):
            bus.shutdown()
    assert wait_until(lambda: server.clients == 0, 2.0)


def test_slcan_server_refuses_hosts_beyond_max_clients_and_a_stalled_host_does_not_block_the_others():
    srv = SlcanServer(port=0, max_clients=2, client_buffer_max=65536, sndbuf=16384).start()
    try:
        stalled = socket.create_connection(("127.0.0.1", srv.port), timeout=2.0)
        stalled.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        stalled.sendall(b"O\r")                                  # opens its channel, then never reads
        reader = socket.create_connection(("127.0.0.1", srv.port), timeout=2.0)
        reader.sendall(b"O\r")
        assert srv.wait_open(2.0, clients=2)
        third = socket.create_connection(("127.0.0.1", srv.port), timeout=2.0)
        third.settimeout(2.0)
        assert third.recv(10) == b"" and srv.refused == 1        # closed at once
        third.close()
        got = bytearray()
        stop = threading.Event()

        def read():
            reader.settimeout(0.05)
            for _ in range(100000):
                if stop.is_set():
                    return
                try:
                    d = reader.recv(65536)
                except socket.timeout:
                    continue
                if not d:
                    return
                got.extend(d)

        th = threading.Thread(target=read, daemon=True)
        th.start()
        m = can.Message(arbitration_id=0x10040A3C, is_extended_id=True, data=bytes(8))
        line = b"T10040A3C80000000000000000\r"
        n = 20000                                             # ~540 kB: far more than the stalled host buffers
        for k in range(n):
            assert srv.send(m)
            if k % 100 == 0:
                time.sleep(0.0005)                            # let the reader keep up (its buffer is 64 kB too)
        assert wait_until(lambda: got.count(line) == n, 5.0)
        stop.set()
        th.join(2.0)
        assert srv.dropped_to_client > 0                      # the stalled host's share, not the reader's
        print(f"stalled host: {srv.dropped_to_client} frames dropped for it, the reading host got all {n}")
        reader.close()
        stalled.close()
    finally:
        srv.stop()
