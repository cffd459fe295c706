"""rtd's MAVLink links: the vehicle link, the optional GCS link, their upkeep and the STATUSTEXT fan-out.

`maintain()` reopens lost stream links (each at most every ~1 s, `Link.maintain`) and reports every change
once (event `link_lost` / `link_restored` + STATUSTEXT). Telemetry goes on `telemetry_links` (the GCS
link, plus the vehicle link with telemetry.on_vehicle_link or without a GCS link).

STATUSTEXT goes on `statustext_links`: the GCS link, and the vehicle link only with
telemetry.statustext_on_vehicle_link (an autopilot would forward it, and a flood of refusals must not
load the vehicle's link); without a GCS link the vehicle link is the only way out and carries them. Texts are rate-limited by a token bucket (`TokenBucket`: statustext_rate_hz,
burst statustext_burst); a text without a token is dropped and counted (`statustext_dropped`), the event
log keeps it.
"""
from __future__ import annotations

import logging
import time

from daemon.safety import SEV_NOTICE, SEV_WARNING
from runtime.events import event
from wire.mavlink import Link, statustexts

log = logging.getLogger("rtd")


class TokenBucket:
    """`rate` tokens per second, at most `burst` stored; `take(now)` spends one if there is one."""

    def __init__(self, rate: float, burst: float, now: float | None = None):
        self.rate, self.burst = float(rate), float(burst)
        self.tokens = self.burst
        self._t = time.monotonic() if now is None else now

    def take(self, now: float | None = None) -> bool:
        now = time.monotonic() if now is None else now
        self.tokens = min(self.burst, self.tokens + max(0.0, now - self._t) * self.rate)
        self._t = now
        if self.tokens >= 1.0:
            self.tokens -= 1.0
            return True
        return False


class LinkSet:
    def __init__(self, vehicle: Link, gcs: Link | None = None, telemetry_on_vehicle: bool = False, *,
                 statustext_on_vehicle: bool = False, statustext_rate_hz: float = 5.0,
                 statustext_burst: int = 10):
        self.vehicle = vehicle
        self.gcs = gcs
        self.all: list[Link] = [vehicle] + ([gcs] if gcs is not None else [])
        self.telemetry_links: list[Link] = [gcs] if gcs is not None else []
        if telemetry_on_vehicle or not self.telemetry_links:
            self.telemetry_links.append(vehicle)
        self.statustext_links: list[Link] = [gcs] if gcs is not None else [vehicle]
        if statustext_on_vehicle and gcs is not None:
            self.statustext_links.append(vehicle)
        self.bucket = TokenBucket(statustext_rate_hz, statustext_burst)
        self.statustext_sent = 0
        self.statustext_dropped = 0
        self.signing_store = None                 # wire.signing.SigningStore when signing is on (assemble)
        self._next_save = 0.0
        self._st_id = 0
        self.mode_name = lambda: ""               # the loop sets it: safety mode for the link events

    def __iter__(self):
        return iter(self.all)

    def send_all(self, msg) -> None:
        for lk in self.all:
            lk.send(msg)

    def statustext(self, severity: int, text: str) -> bool:
        """One STATUSTEXT (chunked beyond 50 characters, one id per text) on the statustext links, if the
        token bucket has a token (else dropped, counted). Returns whether it went out."""
        if not self.statustext_links:
            return False
        if not self.bucket.take():
            self.statustext_dropped += 1
            return False
        self._st_id = self._st_id % 65535 + 1
        for m in statustexts(severity, text, self._st_id):
            for lk in self.statustext_links:
                lk.send(m)
        self.statustext_sent += 1
        return True

    def send_telemetry(self, msgs) -> None:
        for lk in self.telemetry_links:
            if lk.has_peer:
                for m in msgs:
                    lk.send(m)

    def maintain(self) -> None:
        """Reopen lost stream links and report every change once; save the signing state (<= 1/s)."""
        self.save_signing()
        for lk in self.all:
            lk.maintain()
            ch = lk.link_change()
            if ch is None:
                continue
            up, reason = ch
            if up:
                event(log, "link_restored", name=lk.name, url=lk.url, reopens=lk.reopens)
                self.statustext(SEV_NOTICE, f"rtd: link {lk.name} restored")
            else:
                event(log, "link_lost", logging.WARNING, name=lk.name, url=lk.url, reason=reason,
                      mode=self.mode_name())
                self.statustext(SEV_WARNING, f"rtd: link {lk.name} lost: {reason}")

    @property
    def bad_frames(self) -> int:
        return sum(lk.rx_error_total for lk in self.all)

    @property
    def gcs_clients(self) -> int:
        return len(self.gcs.clients) if self.gcs is not None else 0

    @property
    def auth_rejected(self) -> int:
        """Frames refused by signing on any link + vehicle-link datagrams from a foreign peer."""
        return sum(lk.auth_rejected for lk in self.all) + self.vehicle.peer_rejected

    def counters(self) -> dict:
        return {"bad_frames": {lk.name: dict(lk.rx_errors) for lk in self.all},
                "links": {lk.name: lk.counters() for lk in self.all},
                "statustext": {"sent": self.statustext_sent, "dropped": self.statustext_dropped}}

    def save_signing(self, force: bool = False) -> None:
        """Persist the signing state (stream timestamps) when it changed (`force`: now, e.g. before acting
        on a command, so a restart cannot accept its replay)."""
        st = self.signing_store
        if st is None:
            return
        now = time.monotonic()
        if force or (st.dirty and now >= self._next_save):
            st.save()
            self._next_save = now + 1.0

    def close(self) -> None:
        self.save_signing(force=True)
        for lk in self.all:
            lk.close()
