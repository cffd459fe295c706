"""DroneCAN codec (wire.dronecan.codec): RawCommand / NodeStatus encoding, the fast RawCommand encoder, ESC index
checks, lazy imports.

Decoding checks use the ``dronecan`` package's own TransferManager / Transfer.from_frames (not our receiver), plus
a few hand-computed vectors.
"""

from __future__ import annotations

import math
import struct
import subprocess
import sys
from pathlib import Path

import can
import dronecan
import numpy as np
import pytest

from wire.dronecan import (
    RAW_COMMAND_DTID,
    RawCommandEncoder,
    check_esc_indices,
    check_node_id,
    commands_to_raw,
    encode_raw_command_frames,
    sanitize_commands,
)

from tests.unit.test_can import OUR_NODE, dronecan_decode, expected_cmd

ROOT = Path(__file__).resolve().parents[2]


def crc16_ccitt(data: bytes, crc: int = 0xFFFF) -> int:
    for b in data:
        crc ^= b << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) if crc & 0x8000 else (crc << 1)
            crc &= 0xFFFF
    return crc


# ---------------------------------------------------------------- encoding


CASES = [
    [0.0],
    [1.0],
    [-1.0],
    [0.5, -0.25, 0.123, -0.999],
    [1.0, -1.0, 0.0, 0.3333, -0.3333, 0.75, -0.75, 0.01],
    [math.nan, math.inf, -math.inf, 2.5, -7.0, 1e300, -1e-300, 0.5],
    list(np.linspace(-1.2, 1.2, 20)),
]


@pytest.mark.parametrize("u", CASES)
@pytest.mark.parametrize("tid", [0, 7, 31, 32, 45])
def test_raw_command_decodes_with_dronecan(u, tid):
    frames = encode_raw_command_frames(np.array(u), OUR_NODE, 8, tid)
    (t,) = dronecan_decode(frames)
    assert t.data_type_id == RAW_COMMAND_DTID
    assert t.source_node_id == OUR_NODE
    assert t.transfer_priority == 8
    assert not t.service_not_message
    assert t.transfer_id == tid % 32
    cmd = list(t.payload.cmd)
    assert cmd == expected_cmd(u)
    assert all(-8191 <= c <= 8191 for c in cmd)
    # single frame up to 4 ESCs (4 * 14 bits = 7 bytes), else multi-frame
    assert (len(frames) == 1) == (len(u) <= 4)


def test_hand_computed_vectors():
    # int14 little-endian bit packing as libcanard: 8191 -> ff 7c, -8191 -> 01 80
    (m,) = encode_raw_command_frames([1.0], OUR_NODE, 8, 5)
    assert bytes(m.data) == bytes([0xFF, 0x7C, 0xC0 | 5])
    assert m.arbitration_id == (8 << 24) | (1030 << 8) | OUR_NODE
    (m,) = encode_raw_command_frames([-1.0], OUR_NODE, 31, 0)
    assert bytes(m.data) == bytes([0x01, 0x80, 0xC0])
    assert m.arbitration_id >> 24 == 31


def test_multiframe_toggle_transfer_id_and_crc():
    u = [1.0, -1.0, 0.5, -0.5, 0.25, -0.25, 0.125, -0.125]  # 8 * 14 bits = 14 bytes
    sig = dronecan.uavcan.equipment.esc.RawCommand.get_data_type_signature()
    assert sig == 0x217F5C87D7EC951D  # published DSDL signature of RawCommand
    for tid in range(40):
        frames = encode_raw_command_frames(u, OUR_NODE, 8, tid)
        assert len(frames) == 3  # 2 CRC + 14 payload bytes over 7-byte chunks
        tails = [f.data[-1] for f in frames]
        assert [bool(x & 0x80) for x in tails] == [True, False, False]  # start
        assert [bool(x & 0x40) for x in tails] == [False, False, True]  # end
        assert [bool(x & 0x20) for x in tails] == [False, True, False]  # toggle
        assert all((x & 0x1F) == tid % 32 for x in tails)
        body = b"".join(bytes(f.data[:-1]) for f in frames)
        crc, payload = body[0] | (body[1] << 8), body[2:]
        assert crc == crc16_ccitt(struct.pack("<Q", sig) + payload)
        assert dronecan_decode(frames)[0].payload.cmd == expected_cmd(u)

    frames = encode_raw_command_frames(u, OUR_NODE, 8, 3)
    # corrupt one payload byte: dronecan's parser rejects the CRC
    bad = [can.Message(arbitration_id=f.arbitration_id, is_extended_id=True, data=bytes(f.data)) for f in frames]
    d = bytearray(bad[1].data)
    d[2] ^= 0x10
    bad[1].data = d
    with pytest.raises(dronecan.transport.TransferError, match="CRC"):
        dronecan_decode(bad)
    # flip a toggle bit: rejected too
    bad = [can.Message(arbitration_id=f.arbitration_id, is_extended_id=True, data=bytes(f.data)) for f in frames]
    d = bytearray(bad[1].data)
    d[-1] ^= 0x20
    bad[1].data = d
    with pytest.raises(dronecan.transport.TransferError, match="Toggle"):
        dronecan_decode(bad)


def test_fast_encoder_matches_dronecan_byte_for_byte():
    """RawCommandEncoder (the daemon's hot path) == encode_raw_command_frames (dronecan's serialiser)."""


    rng = np.random.default_rng(11)
    for _ in range(1500):
        n = int(rng.integers(0, 21))
        esc = [int(e) for e in rng.permutation(20)[:n]] if rng.random() < 0.5 else list(range(n))
        node, prio, tid = int(rng.integers(1, 128)), int(rng.integers(0, 32)), int(rng.integers(0, 100))
        u = rng.uniform(-1.5, 1.5, n)
        if n:
            u[rng.integers(0, n)] = rng.choice([math.nan, math.inf, -math.inf, 1.0, -1.0, 0.5 / 8191])
        a = sanitize_commands(u)
        fast = RawCommandEncoder(node, prio, esc).frames(a, tid)
        ref = encode_raw_command_frames(a, node, prio, tid, esc)
        assert [(m.arbitration_id, m.is_extended_id, bytes(m.data)) for m in fast] == \
            [(m.arbitration_id, m.is_extended_id, bytes(m.data)) for m in ref], (n, esc, tid)
        if n:
            (t,) = dronecan_decode(fast)
            assert list(t.payload.cmd)[: max(esc) + 1] == commands_to_raw(a, esc)


def test_esc_index_mapping_and_validation():
    assert commands_to_raw([0.5, -1.0], esc_indices=[3, 1]) == [0, -8191, 0, 4096]
    (t,) = dronecan_decode(encode_raw_command_frames([0.5, -1.0], OUR_NODE, 8, 0, esc_indices=[3, 1]))
    assert list(t.payload.cmd) == [0, -8191, 0, 4096]
    with pytest.raises(ValueError):
        encode_raw_command_frames([0.0], 0, 8, 0)  # node id 0 is anonymous
    with pytest.raises(ValueError):
        encode_raw_command_frames([0.0], 128, 8, 0)
    with pytest.raises(ValueError):
        encode_raw_command_frames([0.0], OUR_NODE, 32, 0)
    with pytest.raises(ValueError):
        encode_raw_command_frames([0.0, 0.0], OUR_NODE, 8, 0, esc_indices=[1, 1])
    with pytest.raises(ValueError):
        encode_raw_command_frames([0.0], OUR_NODE, 8, 0, esc_indices=[20])



def test_lazy_import_and_no_sitl_dependency():
    code = (
        "import sys, time; t = time.perf_counter(); import wire.dronecan; "
        "dt = time.perf_counter() - t; "
        "assert 'dronecan' not in sys.modules and 'can' not in sys.modules, sorted(sys.modules); "
        "print(dt)"
    )
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=30)
    assert r.returncode == 0, r.stderr


def test_id_checks_are_public_and_name_the_bad_value():
    check_node_id(1, 0)
    check_node_id(127, 31)
    for nid, prio, what in ((0, 8, "node_id"), (128, 8, "node_id"), (10, -1, "priority"), (10, 32, "priority")):
        with pytest.raises(ValueError, match=what):
            check_node_id(nid, prio)
    assert check_esc_indices((3, 0, 19)) == [3, 0, 19]
    with pytest.raises(ValueError, match="duplicate"):
        check_esc_indices([1, 1])
    with pytest.raises(ValueError, match="0..19"):
        check_esc_indices([20])
    with pytest.raises(ValueError, match="node_id"):
        RawCommandEncoder(0, 8, [0])
