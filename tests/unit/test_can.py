"""Thruster commands over CAN: the ESC output device (wire.dronecan.esc) against the SITL's slcan adapter
emulation and ESC emulation, python-can's virtual bus and socketcan vcan (where available).

The codec alone is tests/unit/test_dronecan_codec.py, the bus layer and its slcan workarounds
tests/unit/test_dronecan_bus.py. All network traffic is on 127.0.0.1; every wait loop is bounded.
"""

from __future__ import annotations

import math
import os
import random
import socket
import subprocess
import time
from pathlib import Path

import can
import dronecan
import numpy as np
import pytest

from wire.dronecan import (
    ARMING_STATUS_DTID,
    CMD_SCALE,
    ESC_STATUS_DTID,
    HEALTH_ERROR,
    HEALTH_OK,
    MODE_INITIALIZATION,
    MODE_OPERATIONAL,
    NODE_STATUS_DTID,
    RAW_COMMAND_DTID,
    DroneCanOutput,
    TransferReceiver,
    encode_node_status_frames,
    encode_raw_command_frames,
)
from sitl.can_esc import EmulatedEscs
from sitl.slcan_server import SlcanServer

ROOT = Path(__file__).resolve().parents[2]
OUR_NODE = 10


# ---------------------------------------------------------------- helpers


def dronecan_decode(msgs):
    """Reassemble + decode with dronecan's own machinery; raises on bad transfers."""
    tm = dronecan.transport.TransferManager()
    out = []
    for m in msgs:
        assert m.is_extended_id
        assert 1 <= len(m.data) <= 8
        frames = tm.receive_frame(dronecan.transport.Frame(m.arbitration_id, bytes(m.data)))
        if frames:
            t = dronecan.transport.Transfer()
            t.from_frames(frames)
            out.append(t)
    assert not tm.active_transfers, "unterminated transfer"
    return out


def expected_cmd(u):
    a = np.array(u, dtype=float)
    a[~np.isfinite(a)] = 0.0
    return [int(round(x * 8191)) for x in np.clip(a, -1, 1)]


def wait_until(pred, timeout_s, step=None, sleep_s=0.002):
    """Bounded polling loop: call step() then pred() until pred() or timeout."""
    deadline = time.monotonic() + timeout_s
    for _ in range(int(timeout_s / sleep_s) + 10):
        if step is not None:
            step()
        if pred():
            return True
        if time.monotonic() > deadline:
            break
        time.sleep(sleep_s)
    return pred()


class ListBus:
    """Minimal stand-in for a python-can bus."""

    def __init__(self):
        self.sent = []
        self.rx = []
        self.fail = False

    def send(self, msg, timeout=None):
        if self.fail:
            raise can.CanOperationError("adapter gone")
        self.sent.append(msg)

    def recv(self, timeout=None):
        if self.fail:
            raise can.CanOperationError("adapter gone")
        return self.rx.pop(0) if self.rx else None

    def shutdown(self):
        pass


def slcan_kwargs(server):
    return {"interface": "slcan", "channel": server.url, "bitrate": 1000000, "sleep_after_open": 0}


def closed_port():
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


@pytest.fixture
def server():
    srv = SlcanServer(port=0).start()
    yield srv
    srv.stop()


@pytest.fixture
def link(server):
    out = DroneCanOutput(slcan_kwargs(server), node_id=OUR_NODE, priority=8, n_thrusters=6)
    assert out.link_ok, out.link_reason
    assert server.wait_open(2.0)
    yield server, out
    out.close()


def test_output_transfer_ids_and_sanitising_with_fake_bus():
    bus = ListBus()
    out = DroneCanOutput(bus=bus, node_id=42, priority=4, esc_indices=[0, 1, 2, 3, 4, 5])
    rng = np.random.default_rng(1)
    sent_u = []
    for k in range(70):
        u = rng.uniform(-1.5, 1.5, 6)
        if k % 7 == 0:
            u[k % 6] = [math.nan, math.inf, -math.inf][k % 3]
        sent_u.append(u)
        assert out.send_commands(u)
    transfers = dronecan_decode(bus.sent)
    assert len(transfers) == 70
    assert [t.transfer_id for t in transfers] == [k % 32 for k in range(70)]
    for t, u in zip(transfers, sent_u):
        assert t.source_node_id == 42 and t.transfer_priority == 4
        assert list(t.payload.cmd) == expected_cmd(u)
    assert out.frames_sent == len(bus.sent)
    assert np.all(np.isfinite(out.last_u)) and np.all(np.abs(out.last_u) <= 1)
    with pytest.raises(ValueError):
        out.send_commands(np.zeros(5))


def test_node_status_at_1hz():
    bus = ListBus()
    out = DroneCanOutput(bus=bus, node_id=42, priority=8, n_thrusters=4)
    sent_at = [t for t in (100.0, 100.3, 100.99, 101.0, 101.5, 102.0, 105.3, 105.9, 106.3) if out.tick(t)]
    assert sent_at == [100.0, 101.0, 102.0, 105.3, 106.3]
    transfers = dronecan_decode(bus.sent)
    assert [t.data_type_id for t in transfers] == [NODE_STATUS_DTID] * 5
    assert [t.transfer_id for t in transfers] == [0, 1, 2, 3, 4]
    assert [t.payload.uptime_sec for t in transfers] == [0, 1, 2, 5, 6]
    for t in transfers:
        assert t.payload.mode == t.payload.MODE_INITIALIZATION     # nobody told it its state yet
        assert t.payload.health == t.payload.HEALTH_OK
        assert t.source_node_id == 42


def test_node_status_and_arming_status_say_what_the_owner_set_and_changes_go_out_at_once():
    bus = ListBus()
    out = DroneCanOutput(bus=bus, node_id=42, priority=8, n_thrusters=4)
    assert out.tick(10.0) and not out.tick(10.2)
    out.set_node_state(HEALTH_ERROR, MODE_OPERATIONAL, 0x0202)      # e.g. fail-safe, odometry stale
    out.set_arming(True)
    assert out.tick(10.3)                                          # a change: at once, not at 11.0
    assert not out.tick(11.0) and out.tick(11.3)                   # then the 1 s cadence from the change
    out.set_arming(False)
    assert out.tick(11.4)
    with pytest.raises(ValueError):
        out.set_node_state(4, MODE_OPERATIONAL)
    with pytest.raises(ValueError):
        out.set_node_state(HEALTH_OK, 5)
    transfers = dronecan_decode(bus.sent)
    got = [(t.data_type_id, t.payload.health, t.payload.mode, t.payload.vendor_specific_status_code)
           if t.data_type_id == NODE_STATUS_DTID else (t.data_type_id, t.payload.status) for t in transfers]
    assert got == [(NODE_STATUS_DTID, HEALTH_OK, MODE_INITIALIZATION, 0),
                   (NODE_STATUS_DTID, HEALTH_ERROR, MODE_OPERATIONAL, 0x0202), (ARMING_STATUS_DTID, 255),
                   (NODE_STATUS_DTID, HEALTH_ERROR, MODE_OPERATIONAL, 0x0202), (ARMING_STATUS_DTID, 255),
                   (NODE_STATUS_DTID, HEALTH_ERROR, MODE_OPERATIONAL, 0x0202), (ARMING_STATUS_DTID, 0)]
    arming = [t for t in transfers if t.data_type_id == ARMING_STATUS_DTID]
    assert [t.transfer_id for t in arming] == [0, 1, 2] and all(t.source_node_id == 42 for t in arming)


# ---------------------------------------------------------------- receiver / emulated ESCs


def test_emulated_escs_decode_and_reject_other_nodes():
    escs = EmulatedEscs(4, node_id=60, esc_indices=[3, 0, 5, 1], accept_from={OUR_NODE})
    u = np.array([0.5, -0.25, 1.0, -1.0])
    for m in encode_raw_command_frames(u, OUR_NODE, 8, 0, esc_indices=[3, 0, 5, 1]):
        escs.feed(m, now=1.0)
    got, t_last, seq = escs.latest_commands()
    assert seq == 1 and t_last == 1.0 and escs.last_source_node_id == OUR_NODE
    np.testing.assert_allclose(got, np.round(u * CMD_SCALE) / CMD_SCALE)
    # same message from a stranger: counted, ignored
    for m in encode_raw_command_frames(-u, 77, 8, 0, esc_indices=[3, 0, 5, 1]):
        escs.feed(m, now=2.0)
    assert escs.rejected_source == 1
    got2, t2, seq2 = escs.latest_commands()
    assert seq2 == 1 and t2 == 1.0
    np.testing.assert_allclose(got2, got)
    # command timeout as an ESC applies it
    assert np.all(escs.commands_at(1.2) == got)
    assert np.all(escs.commands_at(2.0) == 0)


def test_garbage_never_crashes_receivers():
    rng = random.Random(1234)
    escs = EmulatedEscs(8, node_id=60, accept_from={OUR_NODE})
    rxr = TransferReceiver(wanted_dtids=(ESC_STATUS_DTID,))
    good = encode_raw_command_frames(np.full(8, 0.5), OUR_NODE, 8, 1)
    msgs = []
    for _ in range(3000):
        kind = rng.randrange(6)
        if kind == 0:  # random extended frames
            msgs.append(can.Message(arbitration_id=rng.getrandbits(29), is_extended_id=True,
                                    data=bytes(rng.getrandbits(8) for _ in range(rng.randrange(9)))))
        elif kind == 1:  # 11-bit ids
            msgs.append(can.Message(arbitration_id=rng.getrandbits(11), is_extended_id=False,
                                    data=bytes(rng.getrandbits(8) for _ in range(rng.randrange(9)))))
        elif kind == 2:  # remote frames
            msgs.append(can.Message(arbitration_id=rng.getrandbits(29), is_extended_id=True, is_remote_frame=True, dlc=4))
        elif kind == 3:  # RawCommand/Status ids with random tails (start/toggle/end chaos)
            dtid = rng.choice([RAW_COMMAND_DTID, ESC_STATUS_DTID])
            msgs.append(can.Message(arbitration_id=(8 << 24) | (dtid << 8) | rng.randrange(1, 128),
                                    is_extended_id=True,
                                    data=bytes(rng.getrandbits(8) for _ in range(rng.randrange(1, 9)))))
        elif kind == 4:  # frames of a valid transfer, shuffled / partial
            msgs.append(rng.choice(good))
        else:  # error frame
            msgs.append(can.Message(is_error_frame=True))
    for m in msgs:
        escs.feed(m, now=0.0)
        rxr.feed(m)
    assert escs.garbage_rx > 1000 and rxr.garbage_rx > 1000
    assert escs.frames_rx == rxr.frames_rx == len(msgs)
    u, _, _ = escs.latest_commands()
    assert np.all(np.isfinite(u)) and np.all(np.abs(u) <= 1)
    # still works after the storm
    before = escs.latest_commands()[2]
    for m in encode_raw_command_frames(np.full(8, -0.5), OUR_NODE, 8, 9):
        escs.feed(m, now=1.0)
    u, _, seq = escs.latest_commands()
    assert seq == before + 1
    np.testing.assert_allclose(u, -4096 / 8191)


def test_status_rate_and_telemetry_model():
    escs = EmulatedEscs(4, node_id=[60, 61, 62, 63], status_rate_hz=20.0)
    for m in encode_raw_command_frames([1.0, -0.5, 0.0, 0.25], OUR_NODE, 8, 0):
        escs.feed(m, now=0.0)
    frames = []
    for k in range(1000):  # 1 s of simulated time at 1 kHz
        frames += escs.status_frames(k * 0.001, thrust=None)
    transfers = dronecan_decode(frames)
    per_esc = {}
    for t in transfers:
        assert t.data_type_id == ESC_STATUS_DTID
        per_esc.setdefault(t.payload.esc_index, []).append(t)
    assert sorted(per_esc) == [0, 1, 2, 3]
    for e, ts in per_esc.items():
        assert 19 <= len(ts) <= 21
        assert {t.source_node_id for t in ts} == {60 + e}
        assert [t.transfer_id for t in ts] == [k % 32 for k in range(len(ts))]
    last = {e: ts[-1].payload for e, ts in per_esc.items()}
    assert last[0].rpm == 3000 and last[1].rpm == -1500 and last[2].rpm == 0
    assert abs(last[0].voltage - 48.0) < 0.1
    assert last[0].current > last[3].current > last[2].current >= 0
    assert last[0].temperature > 273.0
    # thrust-driven current model / custom callback
    escs2 = EmulatedEscs(2, current_model=lambda i, u, thrust: 3.0 + i)
    (t0,) = dronecan_decode(escs2.status_frame_for(0, 0.0))
    (t1,) = dronecan_decode(escs2.status_frame_for(1, 0.0, thrust=10.0))
    assert t0.payload.current == 3.0 and t1.payload.current == 4.0


# ---------------------------------------------------------------- slcan server


def test_slcan_server_protocol_with_python_can(server):
    bus = can.Bus(interface="slcan", channel=server.url, bitrate=500000, sleep_after_open=0)
    try:
        assert server.wait_open(2.0)
        assert server.bitrate == 500000
        assert bus.get_version(1.0) == (10, 13)
        assert bus.get_serial_number(1.0) == "SITL"
        sent = [
            can.Message(arbitration_id=0x123, is_extended_id=False, data=b"\x01\x02"),
            can.Message(arbitration_id=0x1ABCDEF0, is_extended_id=True, data=bytes(range(8))),
            can.Message(arbitration_id=0x7FF, is_extended_id=False, data=b""),
            can.Message(arbitration_id=0x42, is_extended_id=True, is_remote_frame=True, dlc=3),
        ]
        for m in sent:
            bus.send(m)
        got = [server.recv(1.0) for _ in sent]
        for a, b in zip(sent, got):
            assert b is not None
            assert (a.arbitration_id, a.is_extended_id, a.is_remote_frame, bytes(a.data)) == (
                b.arbitration_id, b.is_extended_id, b.is_remote_frame, bytes(b.data))
        # adapter -> host direction
        for m in sent:
            assert server.send(m)
        rx = []
        deadline = time.monotonic() + 2.0
        while len(rx) < len(sent) and time.monotonic() < deadline:
            m = bus.recv(0.05)
            if m is not None:
                rx.append(m)
        assert [(m.arbitration_id, m.is_extended_id, m.is_remote_frame, bytes(m.data)) for m in rx] == [
            (m.arbitration_id, m.is_extended_id, m.is_remote_frame, bytes(m.data)) for m in sent]
    finally:
        bus.shutdown()
    assert wait_until(lambda: not server.connected, 2.0)


def test_slcan_server_rejects_garbage_lines(server):
    with socket.create_connection(("127.0.0.1", server.port), timeout=2.0) as s:
        def cmd(line: bytes) -> bytes:
            s.sendall(line + b"\r")
            data = b""
            deadline = time.monotonic() + 1.0
            while not data.endswith((b"\r", b"\a")) and time.monotonic() < deadline:
                data += s.recv(64)
            return data

        assert cmd(b"t1232AABB") == b"\a"  # channel closed: transmit refused
        assert cmd(b"S8") == b"\r"
        assert cmd(b"O") == b"\r"
        assert cmd(b"S6") == b"\a"  # bitrate change while open
        assert cmd(b"t1232AABB") == b"z\r"
        assert cmd(b"T1ABCDEF02CCDD") == b"Z\r"
        for junk in (b"tXYZ1AA", b"t1239", b"t1232AA", b"T2ABCDEF000", b"\xff\xfe", b"Q", b"S8x"):
            assert cmd(junk) == b"\a", junk
        s.sendall(b"x" * 1000 + b"\r")  # overlong line: one or more BELLs
        s.settimeout(0.2)
        junk_reply = b""
        try:
            for _ in range(100):
                chunk = s.recv(64)
                if not chunk:
                    break
                junk_reply += chunk
        except socket.timeout:
            pass
        s.settimeout(2.0)
        assert junk_reply and set(junk_reply) == {7}
        assert cmd(b"F") == b"F00\r"
        assert cmd(b"C") == b"\r"
    assert server.bad_lines >= 7
    m1, m2 = server.recv(1.0), server.recv(1.0)
    assert (m1.arbitration_id, bytes(m1.data)) == (0x123, b"\xaa\xbb")
    assert (m2.arbitration_id, bytes(m2.data)) == (0x1ABCDEF0, b"\xcc\xdd")
    assert server.recv(0) is None


# ---------------------------------------------------------------- end to end over slcan


def test_round_trip_commands_over_slcan(link):
    server, out = link
    escs = EmulatedEscs(6, node_id=60, accept_from={OUR_NODE})
    seq = 0
    for k, u in enumerate([
        np.array([0.1, -0.2, 0.3, -0.4, 0.5, -0.6]),
        np.array([math.nan, math.inf, -math.inf, 3.0, -3.0, 1.0]),
        np.zeros(6),
    ]):
        assert out.send_commands(u)
        assert escs.wait_for_command(server.recv, seq, timeout_s=2.0)
        got, t_last, seq = escs.latest_commands()
        assert seq == k + 1 and t_last is not None
        np.testing.assert_allclose(got, np.array(expected_cmd(u)) / CMD_SCALE)
        assert escs.last_source_node_id == OUR_NODE
        assert escs.last_transfer_id == k
    # NodeStatus reaches the ESC side too, saying what it was told
    out.set_node_state(HEALTH_ERROR, MODE_OPERATIONAL, 0x0202)
    assert out.tick(50.0)
    assert wait_until(lambda: OUR_NODE in escs.node_status, 2.0,
                      step=lambda: escs.service(server.recv, None, 50.0))
    assert escs.node_status[OUR_NODE][2:] == (HEALTH_ERROR, MODE_OPERATIONAL)
    # lockstep wait is bounded when nothing comes
    t0 = time.monotonic()
    assert not escs.wait_for_command(server.recv, seq, timeout_s=0.05)
    assert time.monotonic() - t0 < 1.0


def test_status_back_to_daemon(link):
    server, out = link
    # ESC of thruster 5 (index 5) is absent: must come out "missing"
    escs = EmulatedEscs(5, node_id=60, esc_indices=[0, 1, 2, 3, 4])
    assert out.send_commands(np.array([1.0, -1.0, 0.5, -0.5, 0.0, 0.2]))
    assert escs.wait_for_command(server.recv, 0, timeout_s=2.0)
    t = 10.0
    for m in [f for i in range(5) for f in escs.status_frame_for(i, t)]:
        server.send(m)
    assert wait_until(lambda: out.status_rx >= 5, 3.0, step=lambda: out.poll(now_s=t))
    rep = out.status_report(now_s=t + 0.1, timeout_s=0.5)
    assert [r.state.value for r in rep] == ["ok"] * 5 + ["missing"]
    assert [r.rpm for r in rep[:5]] == [3000, -3000, 1500, -1500, 0]
    assert all(abs(r.voltage - 48.0) < 0.1 for r in rep[:5])
    assert all(r.source_node_id == 60 for r in rep[:5])
    assert rep[0].current > rep[2].current > rep[4].current
    assert rep[5].rpm is None
    # nothing new for longer than the timeout: stale
    assert [r.state.value for r in out.status_report(now_s=t + 1.0, timeout_s=0.5)][:5] == ["stale"] * 5
    # error_count rising on ESC 2 -> "error" once, then "ok"
    escs.inject_error(2, 3)
    t = 12.0
    n0 = out.status_rx
    for m in [f for i in range(5) for f in escs.status_frame_for(i, t)]:
        server.send(m)
    assert wait_until(lambda: out.status_rx >= n0 + 5, 3.0, step=lambda: out.poll(now_s=t))
    rep = out.status_report(now_s=t, timeout_s=0.5)
    assert [r.state.value for r in rep] == ["ok", "ok", "error", "ok", "ok", "missing"]
    assert rep[2].error_count == 3 and rep[2].error_count_delta == 3
    assert out.status_report(now_s=t, timeout_s=0.5)[2].state.value == "ok"


def test_daemon_ignores_garbage_and_other_types(link):
    server, out = link
    escs = EmulatedEscs(6, node_id=60)
    status = escs.status_frame_for(1, 0.0)
    assert len(status) == 3  # 14 payload bytes + CRC
    orphan = can.Message(arbitration_id=status[1].arbitration_id, is_extended_id=True, data=bytes(status[1].data))
    bad_crc = [can.Message(arbitration_id=f.arbitration_id, is_extended_id=True, data=bytes(f.data)) for f in status]
    d = bytearray(bad_crc[0].data)
    d[0] ^= 0xFF
    bad_crc[0].data = d
    garbage = [
        can.Message(arbitration_id=0x123, is_extended_id=False, data=b"\x01\x02\x03"),  # 11-bit
        can.Message(arbitration_id=0x1234567, is_extended_id=True, is_remote_frame=True, dlc=2),
        can.Message(arbitration_id=status[0].arbitration_id, is_extended_id=True, data=b""),
        orphan,
        *bad_crc,
    ]
    other = [
        *encode_node_status_frames(5, 77, 24, 0),  # someone's NodeStatus
        *encode_raw_command_frames([0.3], 77, 8, 0),  # someone's RawCommand
        can.Message(arbitration_id=(1 << 7) | (1 << 8) | 55 | (1 << 16), is_extended_id=True, data=b"\xc0"),  # service
    ]
    for m in garbage + other:
        server.send(m)
    for m in status:  # a valid one at the end
        server.send(m)
    assert wait_until(lambda: out.status_rx >= 1, 3.0, step=lambda: out.poll(now_s=1.0))
    c = out.counters()
    assert c["garbage_rx"] == 5, c
    assert c["transfer_errors"] == 1
    assert c["other_rx"] == len(other)
    assert c["frames_rx"] == len(garbage) + len(other) + len(status)
    assert out.link_ok
    rep = out.status_report(now_s=1.0)
    assert rep[1].state.value == "ok" and [r.state.value for r in rep].count("missing") == 5


def test_adapter_disconnect_and_recovery(link):
    server, out = link
    out.reopen_interval_s = 0.2
    escs = EmulatedEscs(6, node_id=60)
    u = np.full(6, 0.25)
    # 1) adapter unplugged (server keeps listening): link drops, then recovers
    assert server.disconnect_client()
    assert wait_until(lambda: not out.link_ok, 3.0, step=lambda: (out.send_commands(u), out.poll()))
    assert out.bus_errors >= 1 and out.link_reason
    assert wait_until(lambda: out.link_ok and server.is_open, 5.0,
                      step=lambda: (out.tick(), out.poll()), sleep_s=0.01)
    assert out.reopens >= 1
    server.drain()
    assert out.send_commands(u)
    assert escs.wait_for_command(server.recv, 0, timeout_s=2.0)

    # 2) adapter gone completely (nothing listening): still no exception
    port = server.port
    server.stop()
    assert wait_until(lambda: not out.link_ok, 3.0, step=lambda: (out.send_commands(u), out.poll(), out.tick()))
    for _ in range(20):
        assert out.send_commands(u) is False
        out.poll()
        out.tick()
        time.sleep(0.02)
    assert not out.link_ok and "reopen" in out.link_reason
    # 3) a server listens again on the same port: recovers by itself
    server2 = SlcanServer(port=port).start()
    try:
        assert wait_until(lambda: out.link_ok and server2.is_open, 5.0,
                          step=lambda: (out.tick(), out.poll()), sleep_s=0.01)
        assert out.send_commands(u)
        escs2 = EmulatedEscs(6, node_id=60)
        assert escs2.wait_for_command(server2.recv, 0, timeout_s=2.0)
        np.testing.assert_allclose(escs2.latest_commands()[0], round(0.25 * 8191) / 8191)
    finally:
        out.close()
        server2.stop()


def test_reopen_paced_and_never_raises():
    t = [1000.0]
    port = closed_port()
    out = DroneCanOutput(
        {"interface": "slcan", "channel": f"socket://127.0.0.1:{port}", "sleep_after_open": 0},
        node_id=OUR_NODE, priority=8, n_thrusters=2, background_reopen=False, clock=lambda: t[0],
    )
    assert not out.link_ok and out.link_reason.startswith("open")
    assert out.reopen_attempts == 1
    for _ in range(50):
        assert out.send_commands([0.1, 0.2]) is False
        out.poll()
        out.tick()
    assert out.reopen_attempts == 1
    t[0] += 0.5
    out.send_commands([0.1, 0.2])
    assert out.reopen_attempts == 1
    t[0] += 0.5
    out.send_commands([0.1, 0.2])
    assert out.reopen_attempts == 2 and out.link_reason.startswith("reopen")
    out.close()
    out.close()


def test_passed_in_bus_errors_are_counted():
    bus = ListBus()
    out = DroneCanOutput(bus=bus, node_id=OUR_NODE, priority=8, n_thrusters=3)
    bus.fail = True
    assert out.send_commands([0.1, 0.2, 0.3]) is False
    assert out.poll() == 0
    assert not out.link_ok and out.bus_errors == 2 and "adapter gone" in out.link_reason
    bus.fail = False
    assert out.send_commands([0.1, 0.2, 0.3])
    assert out.link_ok


def test_round_trip_over_python_can_virtual_bus():
    """Same path as socketcan (recv(0) returns None when idle), in-process."""
    channel = f"rt-test-{os.getpid()}"
    esc_bus = can.Bus(interface="virtual", channel=channel)
    out = DroneCanOutput({"interface": "virtual", "channel": channel}, node_id=OUR_NODE, priority=8,
                         esc_indices=[2, 0, 1])
    try:
        assert out.link_ok
        escs = EmulatedEscs(3, node_id=[61, 62, 63], esc_indices=[2, 0, 1], accept_from={OUR_NODE})
        u = np.array([0.9, -0.1, math.nan])
        assert out.send_commands(u)
        assert escs.wait_for_command(esc_bus.recv, 0, timeout_s=2.0)
        np.testing.assert_allclose(escs.latest_commands()[0], np.array(expected_cmd(u)) / CMD_SCALE)
        frames = []
        for k in range(7):  # 0.3 s at 20 Hz per ESC (staggered): >= 5 each
            frames += escs.status_frames(5.0 + k * 0.05)
        for m in frames:
            esc_bus.send(m)
        assert escs.status_sent >= 15
        assert wait_until(lambda: out.status_rx >= escs.status_sent, 3.0, step=lambda: out.poll(now_s=5.1))
        rep = out.status_report(now_s=5.1)
        assert [r.state.value for r in rep] == ["ok"] * 3
        assert [r.source_node_id for r in rep] == [61, 62, 63]
        assert [r.esc_index for r in rep] == [2, 0, 1]
        assert rep[0].rpm == round(3000 * 0.9)
    finally:
        out.close()
        esc_bus.shutdown()


# ---------------------------------------------------------------- socketcan vcan (where available)


def _make_vcan(name):
    try:
        r = subprocess.run(["ip", "link", "add", "dev", name, "type", "vcan"],
                           capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.TimeoutExpired) as exc:
        return f"cannot run ip: {exc}"
    if r.returncode != 0:
        return (r.stderr or r.stdout).strip() or f"exit {r.returncode}"
    subprocess.run(["ip", "link", "set", "up", name], capture_output=True, timeout=10)
    return None


def test_round_trip_over_vcan():
    name = "vcantest"
    err = _make_vcan(name)
    if err is not None:
        pytest.skip(f"'ip link add dev {name} type vcan' failed (no vcan support here): {err}")
    out = esc_bus = None
    try:
        esc_bus = can.Bus(interface="socketcan", channel=name)
        out = DroneCanOutput({"interface": "socketcan", "channel": name}, node_id=OUR_NODE, priority=8, n_thrusters=8)
        assert out.link_ok, out.link_reason
        escs = EmulatedEscs(8, node_id=60, accept_from={OUR_NODE})
        u = np.linspace(-1, 1, 8)
        assert out.send_commands(u)
        assert escs.wait_for_command(esc_bus.recv, 0, timeout_s=2.0)
        np.testing.assert_allclose(escs.latest_commands()[0], np.array(expected_cmd(u)) / CMD_SCALE)
        for i in range(8):
            for m in escs.status_frame_for(i, 1.0):
                esc_bus.send(m)
        assert wait_until(lambda: out.status_rx >= 8, 3.0, step=lambda: out.poll(now_s=1.0))
        assert [r.state.value for r in out.status_report(now_s=1.0)] == ["ok"] * 8
    finally:
        if out is not None:
            out.close()
        if esc_bus is not None:
            esc_bus.shutdown()
        subprocess.run(["ip", "link", "del", name], capture_output=True, timeout=10)
