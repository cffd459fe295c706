"""MAVLink 2 message signing (https://mavlink.io/en/guide/message_signing.html) on top of pymavlink.

A signed frame carries a 13-byte signature block after the CRC: ``link_id`` (1 byte), ``timestamp``
(48 bits, units of 10 us since 2015-01-01 00:00:00 UTC) and ``signature``, the first 6 bytes of
SHA-256(secret_key + header + payload + crc + link_id + timestamp). pymavlink signs outgoing frames
(`MAVLink_message.sign_packet`) and checks incoming ones (`MAVLink.check_signature`, called from
`decode`). Checked against the spec, its receive check has gaps that `SignedMAVLink` fills:

* pymavlink records a stream's timestamp **before** it verifies the signature, so one forged frame with a
  large timestamp makes every later genuine frame of that stream a "replay" (denial of service). Here the
  signature is verified first; only an authentic frame moves its stream's timestamp.
* pymavlink's outgoing timestamp only counts up by one per frame; the spec wants it to follow the wall
  clock (a peer rejects a *new* stream more than one minute behind its own time). `stamp_outgoing()`
  raises it to the wall clock before each frame (never lowers it).
* The stream timestamps (one per (link id, system id, component id)) and our own timestamp live in memory
  only: after a restart every frame of the last minute could be replayed. `SigningState` saves them to a
  state file (`save()`, atomic) and loads them at start.
* Rejections are counted by reason (`unsigned`, `bad_signature`, `replay`, `old_stream`), apart from
  frames that are no MAVLink at all.

Unsigned frames are refused unless their message is in the allow-list (`allow_unsigned`, message names;
empty by default). A frame signed with a wrong key is refused even if its message is allow-listed.

Key files: 64 hexadecimal characters (the 32-byte key), or any other text: a passphrase, hashed with
SHA-256 exactly as MAVProxy's ``signing setup PASSPHRASE`` does, so the same passphrase works there.
"""
from __future__ import annotations

import hashlib
import json
import os
import struct
import time
from pathlib import Path

from pymavlink.dialects.v20 import common as mavlink2

EPOCH_2015 = 1420070400                  # 2015-01-01 00:00:00 UTC in Unix seconds
NEW_STREAM_WINDOW = 6000 * 1000          # a new stream may be at most 1 min (in 10 us) behind our timestamp
REJECT_REASONS = ("unsigned", "bad_signature", "replay", "old_stream")
_TS = struct.Struct("<IH")


class SigningKeyError(ValueError):
    """A key file that cannot be read or is empty."""


def passphrase_key(passphrase: str) -> bytes:
    """The 32-byte key of a passphrase: SHA-256 of its UTF-8 bytes (MAVProxy's ``signing setup``)."""
    return hashlib.sha256(passphrase.encode("utf-8")).digest()


def parse_key(text: str) -> bytes:
    """A key file's text -> 32-byte key: 64 hex characters as they are, anything else a passphrase."""
    t = text.strip()
    if not t:
        raise SigningKeyError("empty key")
    if len(t) == 64:
        try:
            return bytes.fromhex(t)
        except ValueError:
            pass
    return passphrase_key(t)


def load_key(path: str | os.PathLike) -> bytes:
    try:
        text = Path(path).read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise SigningKeyError(f"{path}: {getattr(e, 'strerror', None) or e}") from None
    try:
        return parse_key(text)
    except SigningKeyError as e:
        raise SigningKeyError(f"{path}: {e}") from None


def now_timestamp(wall: float | None = None) -> int:
    """Signing timestamp now: 10 us units since 2015-01-01 (48 bits)."""
    w = time.time() if wall is None else wall
    return int(max(0.0, w - EPOCH_2015) * 100_000) & 0xFFFFFFFFFFFF


def message_ids(names) -> frozenset[int]:
    """Message names (``"HEARTBEAT"``) -> ids; ValueError naming an unknown one."""
    ids = set()
    for n in names:
        mid = getattr(mavlink2, f"MAVLINK_MSG_ID_{str(n).upper()}", None)
        if mid is None:
            raise ValueError(f"unknown message {n!r}")
        ids.add(int(mid))
    return frozenset(ids)


class SigningState:
    """Key, allow-list, stream timestamps and counters of one link (link id `link_id` for our frames)."""

    def __init__(self, key: bytes, link_id: int = 0, allow_unsigned=(), sign_outgoing: bool = True):
        if len(key) != 32:
            raise ValueError("a signing key has 32 bytes")
        self.key = bytes(key)
        self.link_id = int(link_id) & 0xFF
        self.allow_ids = message_ids(allow_unsigned)
        self.sign_outgoing = bool(sign_outgoing)
        self.timestamp = now_timestamp()                    # our next outgoing timestamp
        self.streams: dict[tuple[int, int, int], int] = {}  # (link id, sysid, compid) -> last authentic ts
        self.rejected = {r: 0 for r in REJECT_REASONS}
        self.accepted = 0                                   # authentic signed frames
        self.unsigned_allowed = 0                           # unsigned frames let through by the allow-list
        self.dirty = False
        self.last_reject = ""
        self._signed_failed = False        # the frame being decoded was signed but failed the check

    # ---- persistence --------------------------------------------------------------------------------
    def to_json(self) -> dict:
        return {"timestamp": self.timestamp,
                "streams": {f"{k[0]}/{k[1]}/{k[2]}": v for k, v in sorted(self.streams.items())}}

    def load_json(self, d: dict) -> None:
        """Restore saved timestamps (our own never goes back; a stream's never below the saved one)."""
        self.timestamp = max(self.timestamp, int(d.get("timestamp", 0)))
        for k, v in (d.get("streams") or {}).items():
            try:
                lid, s, c = (int(x) for x in k.split("/"))
                key = (lid, s, c)
                self.streams[key] = max(self.streams.get(key, 0), int(v))
            except (ValueError, TypeError):
                continue

    # ---- checks (called by SignedMAVLink) -------------------------------------------------------------
    def check(self, msgbuf, src_system: int, src_component: int) -> bool:
        """An incoming signed frame: authentic and newer than its stream? Updates the stream on success."""
        self._signed_failed = True
        link_id = msgbuf[-13]
        lo, hi = _TS.unpack(bytes(msgbuf[-12:-6]))
        ts = lo | (hi << 32)
        h = hashlib.sha256()
        h.update(self.key)
        h.update(bytes(msgbuf[:-6]))
        if h.digest()[:6] != bytes(msgbuf[-6:]):
            return self._reject("bad_signature")
        key = (link_id, src_system, src_component)
        last = self.streams.get(key)
        if last is not None:
            if ts <= last:
                return self._reject("replay")
        elif ts + NEW_STREAM_WINDOW < self.timestamp:
            return self._reject("old_stream")
        self.streams[key] = ts
        self.timestamp = max(self.timestamp, ts)
        self._signed_failed = False
        self.accepted += 1
        self.dirty = True
        return True

    def allow_unsigned(self, msg_id: int) -> bool:
        """pymavlink asks this for an unsigned frame, and for a signed one that failed `check`."""
        if self._signed_failed:            # wrongly signed / replayed: already counted, never allow-listed
            self._signed_failed = False
            return False
        if msg_id in self.allow_ids:
            self.unsigned_allowed += 1
            return True
        self.rejected["unsigned"] += 1
        self.last_reject = "unsigned"
        return False

    def _reject(self, reason: str) -> bool:
        self.rejected[reason] += 1
        self.last_reject = reason
        return False

    def stamp_outgoing(self) -> None:
        """Before signing a frame: our timestamp follows the wall clock (never backwards)."""
        now = now_timestamp()
        if now > self.timestamp:
            self.timestamp = now
            self.dirty = True

    def counters(self) -> dict:
        return {"accepted": self.accepted, "unsigned_allowed": self.unsigned_allowed,
                "streams": len(self.streams), **{f"rejected_{k}": v for k, v in self.rejected.items()}}


class SignedMAVLinkMixin:
    """Mixed into a pymavlink MAVLink class (any dialect): `SigningState`'s receive check (signature first,
    then replay) and its outgoing timestamps."""

    def __init__(self, state: SigningState, *a, **kw):
        super().__init__(*a, **kw)
        self.rt_signing = state
        s = self.signing
        s.secret_key = state.key
        s.link_id = state.link_id
        s.sign_outgoing = state.sign_outgoing
        s.timestamp = state.timestamp
        s.allow_unsigned_callback = lambda _mav, msg_id: state.allow_unsigned(msg_id)

    def check_signature(self, msgbuf, srcSystem, srcComponent) -> bool:   # noqa: N803 (pymavlink's names)
        ok = self.rt_signing.check(msgbuf, srcSystem, srcComponent)
        if ok:
            self.signing.timestamp = max(self.signing.timestamp, self.rt_signing.timestamp)
        return ok

    def before_send(self) -> None:
        st = self.rt_signing
        st.timestamp = max(st.timestamp, self.signing.timestamp)
        st.stamp_outgoing()
        self.signing.timestamp = st.timestamp

    def after_send(self) -> None:
        self.rt_signing.timestamp = self.signing.timestamp


_SIGNED_CLASSES: dict = {}


def signed_mavlink_class(base):
    """The signed variant of pymavlink's MAVLink class `base` (one per dialect, cached)."""
    cls = _SIGNED_CLASSES.get(base)
    if cls is None:
        cls = _SIGNED_CLASSES[base] = type("Signed" + base.__name__, (SignedMAVLinkMixin, base), {})
    return cls


#: the common dialect's signed MAVLink
SignedMAVLink = signed_mavlink_class(mavlink2.MAVLink)


class SigningStore:
    """The state file: the SigningStates of named links, saved atomically as JSON."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        self.states: dict[str, SigningState] = {}
        self.saves = 0
        self.save_errors = 0
        self._saved: dict = {}
        try:
            self._saved = json.loads(self.path.read_text())
            if not isinstance(self._saved, dict):
                self._saved = {}
        except FileNotFoundError:
            self._saved = {}
        except (OSError, ValueError):
            self._saved = {}

    def add(self, name: str, state: SigningState) -> SigningState:
        d = self._saved.get(name)
        if isinstance(d, dict):
            state.load_json(d)
        self.states[name] = state
        return state

    @property
    def dirty(self) -> bool:
        return any(s.dirty for s in self.states.values())

    def save(self) -> bool:
        d = {n: s.to_json() for n, s in self.states.items()}
        tmp = self.path.with_name(f".{self.path.name}.{os.getpid()}.tmp")
        try:
            tmp.write_text(json.dumps(d) + "\n")
            os.replace(tmp, self.path)
        except OSError:
            self.save_errors += 1
            return False
        for s in self.states.values():
            s.dirty = False
        self.saves += 1
        return True
