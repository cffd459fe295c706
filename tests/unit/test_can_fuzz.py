"""Fuzzing the CAN decoders (hypothesis, bounded: a few hundred examples each, seconds in all).

* the SITL adapter's slcan line parser (`sitl.slcan_server.parse_frame_line`): any text is a valid frame or a
  ValueError, never another exception, never an id or a payload out of range;
* rtd's receive path on python-can's real slcan parser (`DroneCanOutput.poll` over pyserial's ``loop://``): any
  bytes from the adapter never raise, never take the link down, never produce an out-of-range ESC report;
* `TransferReceiver.feed`: any frame sequence never raises, counts every frame once;
* esc.Status with arbitrary payload bytes (valid framing and CRC) through the daemon's decoder, and RawCommand
  with arbitrary payload bytes through the ESC emulation: no exception, commands always finite in [-1, 1].
"""
from __future__ import annotations

import binascii

import can
import dronecan
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from daemon.outputs import CanOutput
from sitl.can_esc import EmulatedEscs
from sitl.slcan_server import parse_frame_line
from wire.dronecan import (ESC_STATUS_DTID, RAW_COMMAND_DTID, DroneCanOutput, EscState, TransferReceiver)
from wire import telemetry
from wire.dronecan import bus as canbus
from wire.mavlink import new_mav

FUZZ = settings(max_examples=200, deadline=None, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])

SLCAN_CHARS = "tTrRdDbBxZzOCS0123456789ABCDEFabcdefg -+_\a\r\n\x00\xff"


# ---------------------------------------------------------------- SITL: slcan line parser

slcan_text = st.one_of(
    st.text(alphabet=SLCAN_CHARS, max_size=80),
    st.text(max_size=12),
    # almost-valid frame lines: letter, id, dlc, data of any (mis)matching length
    st.builds(lambda k, i, d, data: k + i + d + data, st.sampled_from("tTrRdDbB"),
              st.text(alphabet="0123456789ABCDEFabcdef+- _", min_size=0, max_size=9),
              st.text(alphabet="0123456789ABCDEFG", max_size=1),
              st.text(alphabet="0123456789ABCDEFabcdef _", max_size=140)),
)


@FUZZ
@given(slcan_text)
def test_slcan_line_parser_gives_a_valid_frame_or_a_value_error(line):
    try:
        m = parse_frame_line(line)
    except ValueError:
        return
    limit = (1 << 29) if m.is_extended_id else (1 << 11)
    assert 0 <= m.arbitration_id < limit
    assert len(m.data) <= (64 if m.is_fd else 8)
    if not m.is_remote_frame:
        assert len(m.data) == m.dlc
        assert line[1:].upper().endswith(bytes(m.data).hex().upper())


# ---------------------------------------------------------------- rtd: python-can's slcan parser + poll

_DEV: dict = {}


def loop_device():
    """One DroneCanOutput on python-can's slcan bus over pyserial's ``loop://`` (what is written is read back),
    kept across examples: left-over partial lines are part of the fuzz."""
    if "dev" not in _DEV:
        bus = canbus.install_read_ahead(can.Bus(interface="slcan", channel="loop://", sleep_after_open=0))
        bus.serialPortOrig.reset_input_buffer()
        _DEV["bus"] = bus
        _DEV["dev"] = DroneCanOutput(bus=bus, node_id=10, n_thrusters=4, max_frames_per_poll=1000, max_poll_s=1.0)
    return _DEV["bus"], _DEV["dev"]


@pytest.fixture(scope="module", autouse=True)
def _close_loop_device():
    yield
    if "dev" in _DEV:
        _DEV["dev"].close()
        canbus.shutdown_bus(_DEV["bus"])


adapter_bytes = st.one_of(
    st.binary(max_size=200),
    st.lists(slcan_text, max_size=8).map(lambda ls: "\r".join(ls).encode("utf-8", "replace") + b"\r"),
)


@FUZZ
@given(adapter_bytes)
def test_any_adapter_bytes_never_raise_never_take_the_link_down(data):
    bus, dev = loop_device()
    bus.serialPortOrig.port.write(data)
    for _ in range(20):                       # bounded: each poll reads what is pending within its budget
        dev.poll(0.0)
        if not canbus.rx_pending(bus):
            break
    assert dev.link_ok and dev.bus_errors == 0
    for r in dev.status_report(0.0, timeout_s=1.0):
        assert isinstance(r.state, EscState)


# ---------------------------------------------------------------- transfer reassembly

frame = st.builds(
    lambda ext, cid, data, remote, fd, err: can.Message(arbitration_id=cid, is_extended_id=ext, data=data,
                                                        is_remote_frame=remote, is_fd=fd, is_error_frame=err,
                                                        check=False),
    st.integers(0, 7).map(lambda k: k != 0),          # mostly 29-bit frames, some 11-bit
    st.one_of(st.integers(0, (1 << 29) - 1),
              # DroneCAN-looking ids: wanted types from a few nodes
              st.builds(lambda p, d, n: (p << 24) | (d << 8) | n, st.integers(0, 31),
                        st.sampled_from([ESC_STATUS_DTID, RAW_COMMAND_DTID, 341, 1100]), st.integers(0, 127)),
              st.integers(-5, 1 << 31)),
    st.binary(max_size=12),
    st.booleans(), st.booleans(), st.integers(0, 20).map(lambda k: k == 0),
)


@FUZZ
@given(st.lists(frame, max_size=40))
def test_transfer_receiver_never_raises_and_counts_every_frame(frames):
    rx = TransferReceiver(wanted_dtids=(ESC_STATUS_DTID, RAW_COMMAND_DTID), max_frames_per_transfer=8,
                          max_active_transfers=4)
    for m in frames:
        t = rx.feed(m)
        if t is not None:
            assert t.data_type_id in (ESC_STATUS_DTID, RAW_COMMAND_DTID) and 1 <= t.source_node_id <= 127
    assert rx.frames_rx == len(frames)
    assert rx.active_transfers <= 4 + 1
    assert rx.garbage_rx + rx.other_rx + rx.error_frames_rx + rx.transfers_rx <= len(frames)


# ---------------------------------------------------------------- arbitrary payloads with valid framing


def transfer_frames(payload: bytes, dtid: int, node: int, tid: int, base_crc: int) -> list:
    """A broadcast transfer of ``payload`` bytes framed as DroneCAN v0 does (CRC seeded with ``base_crc``)."""
    can_id = (16 << 24) | (dtid << 8) | node
    if len(payload) <= 7:
        return [can.Message(arbitration_id=can_id, is_extended_id=True, data=payload + bytes((0xC0 | tid,)))]
    crc = binascii.crc_hqx(payload, base_crc)
    buf = bytes((crc & 0xFF, crc >> 8)) + payload
    out, toggle = [], 0
    for off in range(0, len(buf), 7):
        tail = (0x80 if off == 0 else 0) | (0x40 if off + 7 >= len(buf) else 0) | toggle | tid
        out.append(can.Message(arbitration_id=can_id, is_extended_id=True, data=buf[off:off + 7] + bytes((tail,))))
        toggle ^= 0x20
    return out


def base_crc(msg) -> int:
    return dronecan.get_dronecan_data_type(msg).base_crc


class ListBus:
    def __init__(self):
        self.rx = []

    def send(self, msg, timeout=None):
        pass

    def recv(self, timeout=None):
        return self.rx.pop(0) if self.rx else None

    def shutdown(self):
        pass


STATUS_CRC = base_crc(dronecan.uavcan.equipment.esc.Status())
RAW_CRC = base_crc(dronecan.uavcan.equipment.esc.RawCommand())


@FUZZ
@given(st.lists(st.binary(min_size=0, max_size=20), min_size=1, max_size=6))
def test_esc_status_with_arbitrary_payload_never_raises_and_reports_in_range(payloads):
    bus = ListBus()
    dev = DroneCanOutput(bus=bus, node_id=10, esc_indices=[0, 1, 2, 19])
    co = CanOutput(dev)
    for k, p in enumerate(payloads):
        bus.rx.extend(transfer_frames(p, ESC_STATUS_DTID, 60, k % 32, STATUS_CRC))
    dev.poll(1.0)
    assert dev.link_ok
    rep = co.esc_report()
    for r in dev.status_report(1.0, timeout_s=0.5) + rep:
        assert isinstance(r.state, EscState) and 0 <= r.esc_index <= 19
        if r.state is not EscState.MISSING:
            assert -(1 << 17) <= r.rpm < (1 << 17) and 0 <= r.power_rating_pct <= 127
            assert 0 <= r.error_count < (1 << 32) and r.error_count_delta >= 0
    # float16 fields may be NaN / inf on the bus: the GCS messages built from the report still pack
    mav = new_mav(1, 191)
    for m in telemetry.esc_messages(rep, 0, 0):
        m.pack(mav)


def pack_int14(values) -> bytes:
    """``int14[<=20] cmd`` as DroneCAN v0 serialises it (each value: low byte, then its top six bits)."""
    bits = 0
    for v in values:
        x = v & 0x3FFF
        bits = (bits << 14) | ((x & 0xFF) << 6) | (x >> 8)
    pad = (-14 * len(values)) % 8
    return (bits << pad).to_bytes((14 * len(values) + pad) // 8, "big")


def test_pack_int14_is_dronecans_serialisation():
    cmd = [-8192, 8191, 0, -1, 4095]
    t = dronecan.transport.Transfer()
    t.from_frames([dronecan.transport.Frame(m.arbitration_id, bytes(m.data))
                   for m in transfer_frames(pack_int14(cmd), RAW_COMMAND_DTID, 10, 0, RAW_CRC)])
    assert list(t.payload.cmd) == cmd


@FUZZ
@given(st.lists(st.one_of(st.binary(min_size=0, max_size=40),
                          st.lists(st.integers(-8192, 8191), max_size=20).map(pack_int14)), min_size=1, max_size=6))
def test_raw_command_with_arbitrary_payload_never_yields_an_out_of_range_command(payloads):
    escs = EmulatedEscs(8, accept_from={10})
    for k, p in enumerate(payloads):
        for m in transfer_frames(p, RAW_COMMAND_DTID, 10, k % 32, RAW_CRC):
            escs.feed(m, now=1.0)
        u, _, _ = escs.latest_commands()
        assert np.all(np.isfinite(u)) and np.all(np.abs(u) <= 1.0)
        assert np.all(np.abs(escs.commands_at(1.0)) <= 1.0)
