"""MAVLink 2 signing (wire/signing.py): interop with pymavlink's own signing, the spec's signature and
timestamp, the gaps filled (signature before replay check, wall-clock timestamps, persistence), counters.

No sockets: frames are packed and parsed in memory."""
from __future__ import annotations

import hashlib
import json
import struct
import time

import pytest

from pymavlink.dialects.v20 import common as mavlink2
from wire.mavlink import M, heartbeat, new_mav
from wire.signing import (EPOCH_2015, SignedMAVLink, SigningKeyError, SigningState, SigningStore, load_key,
                          now_timestamp, parse_key, passphrase_key)

KEY = bytes(range(32))


def stock_mav(key: bytes, sys_id=255, comp=190, link_id=0, timestamp=None):
    """pymavlink's own MAVLink set up for signing as mavutil.setup_signing does."""
    mav = mavlink2.MAVLink(None, srcSystem=sys_id, srcComponent=comp)
    mav.robust_parsing = True
    mav.signing.secret_key = key
    mav.signing.sign_outgoing = True
    mav.signing.link_id = link_id
    mav.signing.timestamp = now_timestamp() if timestamp is None else timestamp
    return mav


def hb():
    return heartbeat(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, M.MAV_STATE_ACTIVE)


def arm():
    return M.MAVLink_command_long_message(1, 191, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)


def parse(mav, buf):
    out = mav.parse_buffer(buf) or []
    return [m for m in out if m.get_type() != "BAD_DATA"]


def test_key_files_hex_and_mavproxy_passphrase(tmp_path):
    hexkey = tmp_path / "hex.key"
    hexkey.write_text(KEY.hex() + "\n")
    assert load_key(hexkey) == KEY
    pp = tmp_path / "pass.key"
    pp.write_text("correct horse battery staple\n")
    # MAVProxy's `signing setup PASSPHRASE`: sha256 of the passphrase bytes
    assert load_key(pp) == passphrase_key("correct horse battery staple") == \
        hashlib.sha256(b"correct horse battery staple").digest()
    assert parse_key("zz" * 32) == passphrase_key("zz" * 32)     # 64 chars but not hex: a passphrase
    (tmp_path / "empty.key").write_text("  \n")
    with pytest.raises(SigningKeyError, match="empty"):
        load_key(tmp_path / "empty.key")
    with pytest.raises(SigningKeyError):
        load_key(tmp_path / "missing.key")


def test_timestamp_units_are_10us_since_2015():
    assert now_timestamp(EPOCH_2015) == 0
    assert now_timestamp(EPOCH_2015 + 1.0) == 100_000
    assert abs(now_timestamp() - (time.time() - EPOCH_2015) * 1e5) < 1e5


def test_signature_is_the_specs_sha256_and_interoperates_with_pymavlink():
    ours = new_mav(1, 191, SigningState(KEY, link_id=1))
    buf = hb().pack(ours)
    assert buf[2] & mavlink2.MAVLINK_IFLAG_SIGNED and len(buf) == 12 + 9 + 13   # header, payload, crc... + sig
    assert buf[-13] == 1                                                         # link id
    lo, hi = struct.unpack("<IH", buf[-12:-6])
    assert abs((lo | hi << 32) - now_timestamp()) < 200_000                      # follows the wall clock
    assert buf[-6:] == hashlib.sha256(KEY + buf[:-6]).digest()[:6]               # the spec's signature
    stock = stock_mav(KEY, 2, 1)
    assert [m.get_type() for m in parse(stock, buf)] == ["HEARTBEAT"]            # pymavlink accepts ours
    st = SigningState(KEY)
    ours_rx = new_mav(1, 191, st)
    got = parse(ours_rx, arm().pack(stock_mav(KEY)))                             # and we accept pymavlink's
    assert [m.get_type() for m in got] == ["COMMAND_LONG"] and got[0].get_signed() and st.accepted == 1


def test_unsigned_wrong_key_and_replay_refused_and_counted():
    st = SigningState(KEY)
    rx = new_mav(1, 191, st)
    plain = new_mav(255, 190)
    assert parse(rx, arm().pack(plain)) == []                                    # unsigned
    assert parse(rx, arm().pack(stock_mav(bytes(32)))) == []                     # another key
    good = arm().pack(stock_mav(KEY))
    assert len(parse(rx, good)) == 1
    assert parse(rx, good) == []                                                 # the same frame again
    assert st.rejected == {"unsigned": 1, "bad_signature": 1, "replay": 1, "old_stream": 0}
    # a new stream more than a minute behind our time: refused
    old = arm().pack(stock_mav(KEY, sys_id=9, timestamp=now_timestamp() - 70 * 100_000))
    assert parse(rx, old) == [] and st.rejected["old_stream"] == 1


def test_forged_timestamp_does_not_poison_the_stream_unlike_stock_pymavlink():
    future = now_timestamp() + 10 ** 9
    forged = arm().pack(stock_mav(bytes([7]) * 32, timestamp=future))           # wrong key, huge timestamp
    genuine = arm().pack(stock_mav(KEY))
    stock = stock_mav(KEY, 1, 191)
    stock.signing.allow_unsigned_callback = None
    assert parse(stock, forged) == [] and parse(stock, genuine) == []            # pymavlink: DoS by one frame
    rx = new_mav(1, 191, SigningState(KEY))
    assert parse(rx, forged) == [] and len(parse(rx, genuine)) == 1              # ours: signature first


def test_allow_list_lets_unsigned_through_but_never_a_wrongly_signed_frame():
    st = SigningState(KEY, allow_unsigned=("HEARTBEAT",))
    rx = new_mav(1, 191, st)
    assert [m.get_type() for m in parse(rx, hb().pack(new_mav(255, 190)))] == ["HEARTBEAT"]
    assert st.unsigned_allowed == 1
    assert parse(rx, arm().pack(new_mav(255, 190))) == []                        # not allow-listed
    assert parse(rx, hb().pack(stock_mav(bytes(32)))) == []                      # signed, wrong key
    assert st.rejected["unsigned"] == 1 and st.rejected["bad_signature"] == 1


def test_replay_protection_survives_a_restart(tmp_path):
    path = tmp_path / "signing-state.json"
    store = SigningStore(path)
    st = store.add("gcs", SigningState(KEY, link_id=1))
    rx = new_mav(1, 191, st)
    frames = [arm().pack(m) for m in [stock_mav(KEY)] for _ in range(3)]
    assert all(len(parse(rx, f)) == 1 for f in frames)
    our_ts = st.timestamp
    assert store.dirty and store.save() and not store.dirty
    saved = json.loads(path.read_text())
    assert saved["gcs"]["streams"] and saved["gcs"]["timestamp"] == our_ts
    # a new process: the recorded frames are replays; our own timestamp never goes back
    store2 = SigningStore(path)
    st2 = store2.add("gcs", SigningState(KEY, link_id=1))
    st2.timestamp = 0
    st2.load_json(saved["gcs"])
    rx2 = new_mav(1, 191, st2)
    assert all(parse(rx2, f) == [] for f in frames) and st2.rejected["replay"] == 3
    assert st2.timestamp >= our_ts
    # without the saved state the same frames would pass (what the persistence prevents)
    assert len(parse(new_mav(1, 191, SigningState(KEY)), frames[0])) == 1


def test_outgoing_timestamp_never_goes_back_and_follows_the_clock():
    st = SigningState(KEY)
    mav = new_mav(1, 191, st)
    assert isinstance(mav, SignedMAVLink)
    st.timestamp = now_timestamp() + 500_000            # e.g. restored from a state file written "ahead"
    ts = []
    for _ in range(3):
        mav.before_send()
        buf = hb().pack(mav)
        mav.after_send()
        lo, hi = struct.unpack("<IH", buf[-12:-6])
        ts.append(lo | hi << 32)
    assert ts[0] >= now_timestamp() and ts == sorted(set(ts))
