"""Bus access (wire.dronecan.bus): each python-can slcan workaround against the layer below it, and `CanBus`'s link
state / reopen / poll budget against a fake python-can bus.

The slcan workarounds are checked with python-can's real ``slcanBus`` on pyserial's ``loop://`` port (what is
written is read back), or with a fake pyserial port where the quirk is pyserial's. No network, no sleeps.
"""
from __future__ import annotations

import queue
import socket

import can
import pytest
import serial

from wire.dronecan import CanBus
from wire.dronecan import bus as canbus


def frames_of_one_transfer():
    return [
        can.Message(arbitration_id=0x0804060A, is_extended_id=True, data=bytes([0x12, 0x34, 0, 0, 0, 0, 0xFF, 0x80])),
        can.Message(arbitration_id=0x0804060A, is_extended_id=True, data=bytes([1, 2, 3, 0x20])),
        can.Message(arbitration_id=0x123, is_extended_id=False, data=b""),
        can.Message(arbitration_id=0x7FF, is_extended_id=False, data=bytes(range(8))),
    ]


@pytest.fixture
def loop_bus():
    bus = can.Bus(interface="slcan", channel="loop://", sleep_after_open=0)
    bus.serialPortOrig.reset_input_buffer()          # the "O" python-can wrote at open
    yield bus
    canbus.shutdown_bus(bus)


def read_all(port) -> bytes:
    out = b""
    for _ in range(100):
        n = port.in_waiting
        if not n:
            break
        out += port.read(n)
    return out


def test_slcan_write_writes_what_python_can_send_writes_in_one_call(loop_bus):
    frames = frames_of_one_transfer()
    port = loop_bus.serialPortOrig
    for m in frames:
        loop_bus.send(m, timeout=0.5)
    reference = read_all(port)
    assert reference.count(b"\r") == len(frames)
    assert canbus.slcan_lines(frames) == reference

    calls = []

    class CountingPort:
        write_timeout = None

        def write(self, data):
            calls.append(("write", data))

        def flush(self):
            calls.append(("flush",))

    p = CountingPort()
    canbus.slcan_write(p, frames, 0.25)
    assert calls == [("write", reference), ("flush",)] and p.write_timeout == 0.25
    with pytest.raises(ValueError):
        canbus.slcan_lines([can.Message(arbitration_id=1, is_remote_frame=True)])


def test_slcan_write_lines_parse_back_through_python_can_with_read_ahead(loop_bus):
    frames = frames_of_one_transfer()
    canbus.install_read_ahead(loop_bus)
    assert isinstance(loop_bus.serialPortOrig, canbus.ReadAheadPort)
    canbus.install_read_ahead(loop_bus)                       # idempotent: not wrapped twice
    assert not isinstance(loop_bus.serialPortOrig.port, canbus.ReadAheadPort)
    canbus.slcan_write(loop_bus.serialPortOrig, frames, 0.5)
    got = [loop_bus.recv(timeout=0.5) for _ in frames]
    assert [(m.arbitration_id, m.is_extended_id, bytes(m.data)) for m in got] == \
           [(m.arbitration_id, m.is_extended_id, bytes(m.data)) for m in frames]


class FakeSocketPort:
    """pyserial 3.5 ``socket://`` as python-can sees it: ``_socket``, ``in_waiting`` 0/1, ``read(size)``."""

    def __init__(self, sock):
        self._socket = sock
        self.reads = 0
        self.write_timeout = None
        self.closed = False

    @property
    def in_waiting(self):
        return 1

    def read(self, size=1):
        self.reads += 1
        return b""

    def reset_input_buffer(self):
        pass

    def close(self):
        self.closed = True


def test_read_ahead_serves_a_line_from_one_recv_on_a_socket_port():
    a, b = socket.socketpair()
    try:
        port = FakeSocketPort(a)
        ra = canbus.ReadAheadPort(port)
        line = b"T0804060A81234000000FF80\r"
        b.sendall(line)
        assert ra.in_waiting == len(line)                    # a byte count, not pyserial's 0/1
        got = b"".join(ra.read(1) for _ in range(len(line)))
        assert got == line and port.reads == 0               # no per-byte read of the port
        assert ra.read(1) == b"" and port.reads == 1         # empty: falls through with the port's timeout
        ra.write_timeout = 0.3                               # attributes pass through
        assert port.write_timeout == 0.3
        b.close()
        with pytest.raises(serial.SerialException, match="disconnected"):
            ra.read(1)
    finally:
        a.close()
        b.close()


class FakeTtyPort:
    def __init__(self, data: bytes):
        self.data = bytearray(data)
        self.reads = []

    @property
    def in_waiting(self):
        return len(self.data)

    def read(self, size=1):
        self.reads.append(size)
        out = bytes(self.data[:size])
        del self.data[:size]
        return out

    def reset_input_buffer(self):
        self.data.clear()


def test_read_ahead_reads_a_tty_in_one_call():
    port = FakeTtyPort(b"Z\rZ\rZ\r")
    ra = canbus.ReadAheadPort(port)
    assert b"".join(ra.read(1) for _ in range(6)) == b"Z\rZ\rZ\r"
    assert port.reads == [6]
    port.data.extend(b"xyz")
    assert ra.in_waiting == 3
    ra.reset_input_buffer()
    assert ra.in_waiting == 0 and not port.data


class FakeSerialBus:
    """A python-can serial-line bus: ``serialPortOrig`` + ``_queue`` + recv returning lines' frames or None."""

    def __init__(self, port, items=()):
        self.serialPortOrig = port
        self._queue = queue.SimpleQueue()
        self.items = list(items)
        self.shutdowns = 0

    def recv(self, timeout=None):
        item = self.items.pop(0)
        if isinstance(item, Exception):
            raise item
        return item

    def send(self, msg, timeout=None):
        pass

    def shutdown(self):
        self.shutdowns += 1


class Pending:
    def __init__(self, n):
        self.n = n

    @property
    def in_waiting(self):
        if self.n is None:
            raise OSError("port gone")
        return self.n


def test_rx_pending_looks_at_the_port_and_python_cans_line_queue():
    bus = FakeSerialBus(Pending(0))
    assert not canbus.rx_pending(bus)
    bus._queue.put_nowait("T0000000A0")                   # a line get_version() queued
    assert canbus.rx_pending(bus)
    assert canbus.rx_pending(FakeSerialBus(Pending(5)))
    assert canbus.rx_pending(FakeSerialBus(Pending(None)))  # let recv() raise the real error
    assert not canbus.rx_pending(object())                  # not a serial-line bus


def test_shutdown_bus_closes_port_and_socket_when_python_can_shutdown_fails(loop_bus, monkeypatch):
    port = loop_bus.serialPortOrig

    def dead_write(data):
        raise serial.SerialException("write failed: peer gone")

    monkeypatch.setattr(port, "write", dead_write)
    with pytest.raises(can.CanError):                      # python-can's own shutdown stops at writing "C"
        loop_bus.shutdown()
    assert port.is_open, "python-can now closes the port itself: shutdown_bus's workaround may go"
    canbus.shutdown_bus(loop_bus)
    assert not port.is_open

    a, b = socket.socketpair()
    try:
        sport = FakeSocketPort(a)
        bus = FakeSerialBus(canbus.ReadAheadPort(sport))
        bus.shutdown = lambda: (_ for _ in ()).throw(can.CanOperationError("Could not write"))
        canbus.shutdown_bus(bus)
        assert sport.closed and a.fileno() == -1            # pyserial's close() may leave the socket open
    finally:
        a.close()
        b.close()


class FakeBus:
    def __init__(self):
        self.sent = []
        self.rx = []
        self.fail = None
        self.shutdowns = 0

    def send(self, msg, timeout=None):
        if self.fail:
            raise self.fail
        self.sent.append((msg, timeout))

    def recv(self, timeout=None):
        if self.fail:
            raise self.fail
        return self.rx.pop(0) if self.rx else None

    def shutdown(self):
        self.shutdowns += 1


def test_canbus_link_state_follows_what_a_passed_in_bus_says():
    fb = FakeBus()
    b = CanBus(bus=fb, send_timeout_s=0.02)
    assert b.link_ok and b.raw is fb and not b.owns_bus
    m = frames_of_one_transfer()[:2]
    assert b.send(m) and [t for _, t in fb.sent] == [0.02, 0.02]
    fb.fail = can.CanOperationError("adapter gone")
    assert not b.send(m)
    assert not b.link_ok and b.link_reason == "send: CanOperationError: adapter gone" and b.bus_errors == 1
    assert list(b.received(10, 1.0)) == [] and b.bus_errors == 2 and b.link_reason.startswith("recv:")
    assert fb.shutdowns == 0 and b.raw is fb                 # never shut down nor reopened: not ours
    fb.fail = None
    fb.rx = list(m) * 3
    assert len(list(b.received(4, 1.0))) == 4 and b.link_ok  # bounded by max_frames; link back up
    assert len(list(b.received(10, 1.0))) == 2
    b.close()
    assert fb.shutdowns == 0 and not b.link_ok and b.link_reason == "closed" and not b.send(m)


def test_canbus_serial_line_poll_reads_past_acks_and_stops_when_nothing_is_pending():
    msg = frames_of_one_transfer()[0]
    port = Pending(1)
    items = [None, None, msg, None, msg]                     # acks / partial lines read as None by python-can
    fb = FakeSerialBus(port, items)
    b = CanBus(bus=fb)
    got = []
    for m in b.received(100, 1.0):
        got.append(m)
        if not fb.items:
            port.n = 0
    assert got == [msg, msg] and not fb.items
    fb.items = [msg]
    port.n = 0
    assert list(b.received(100, 1.0)) == [] and fb.items == [msg]   # nothing pending: recv not called


def test_canbus_opens_reopens_paced_and_closes_what_it_opened(monkeypatch):
    t = [0.0]
    opened = []
    fail = [OSError("no such device")]

    def fake_open(kwargs):
        assert kwargs == {"interface": "slcan", "channel": "/dev/ttyACM9"}
        if fail[0] is not None:
            raise fail[0]
        opened.append(FakeBus())
        return opened[-1]

    monkeypatch.setattr(canbus, "open_bus", fake_open)
    b = CanBus({"interface": "slcan", "channel": "/dev/ttyACM9"}, reopen_interval_s=1.0, background_reopen=False,
               clock=lambda: t[0])
    assert not b.link_ok and b.link_reason == "open: OSError: no such device" and b.reopen_attempts == 1
    assert not b.ready() and b.reopen_attempts == 1          # paced
    t[0] = 1.0
    assert not b.ready() and b.reopen_attempts == 2 and b.link_reason.startswith("reopen: OSError")
    fail[0] = None
    t[0] = 1.5
    assert not b.send([]) and b.reopen_attempts == 2
    t[0] = 2.0
    assert b.send(frames_of_one_transfer()) and b.link_ok and b.reopens == 1 and b.raw is opened[0]
    opened[0].fail = OSError("EIO")
    assert not b.send(frames_of_one_transfer()) and b.raw is None and b.bus_errors == 3
    t[0] = 3.0
    assert b.ready() and b.raw is opened[1] and b.reopens == 2
    b.close()
    assert opened[1].shutdowns == 1 and not b.ready()
    b.close()                                                # idempotent
    assert opened[1].shutdowns == 1
