"""Serial vehicle links open with exclusive access (issue 15 item 9): pyserial's ``exclusive=True`` is
passed, and a port another program holds exclusively is a LinkError that says it is busy. A pseudo-terminal
stands in for the serial port (os.openpty: a real tty device, no hardware)."""
from __future__ import annotations

import os
import select

import pytest
import serial

from wire.mavlink import LinkError, M, SerialLink, new_mav, open_link


@pytest.fixture()
def pty_port():
    master, slave = os.openpty()
    path = os.ttyname(slave)
    yield master, path
    os.close(slave)
    os.close(master)


def test_serial_link_passes_exclusive_to_pyserial(monkeypatch):
    seen = {}

    class FakeSerial:
        def __init__(self, port, baud, **kw):
            seen.update(kw, port=port, baud=baud)

        def close(self):
            pass

    monkeypatch.setattr(serial, "Serial", FakeSerial)
    lk = open_link("/dev/ttyFAKE0,57600", "vehicle")
    assert isinstance(lk, SerialLink)
    assert seen == {"port": "/dev/ttyFAKE0", "baud": 57600, "timeout": 0, "write_timeout": 0, "exclusive": True}
    lk.close()


def test_a_port_held_exclusively_is_a_busy_link_error(pty_port):
    master, path = pty_port
    holder = serial.Serial(path, 115200, timeout=0, exclusive=True)      # e.g. MAVProxy on the port
    try:
        with pytest.raises(LinkError, match=r"port busy: another program holds .* open with exclusive access"):
            open_link(path, "vehicle")
    finally:
        holder.close()
    lk = open_link(path, "vehicle")                                       # released: rtd's link opens
    try:
        with pytest.raises(serial.SerialException, match="exclusively lock"):
            serial.Serial(path, 115200, timeout=0, exclusive=True)       # and now rtd holds it
        mav = new_mav(255, 190)
        os.write(master, M.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(mav))
        got = []
        for _ in range(50):                                               # bounded: 50 reads
            got += lk.read()
            if got:
                break
            select.select([lk], [], [], 0.02)
        assert [m.get_type() for m in got] == ["HEARTBEAT"]               # the exclusive link still works
    finally:
        lk.close()


def test_a_missing_port_is_not_called_busy(tmp_path):
    with pytest.raises(LinkError) as e:
        open_link(str(tmp_path / "ttyNONE"), "vehicle")
    assert "busy" not in str(e.value)
