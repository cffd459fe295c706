"""rtd's MAVLink links: the vehicle link, the optional GCS link, their upkeep and the STATUSTEXT fan-out.

`maintain()` reopens lost stream links (each at most every ~1 s, `Link.maintain`) and reports every change
once (event `link_lost` / `link_restored` + STATUSTEXT). `statustext` goes out on every link; telemetry on
`telemetry_links` (the GCS link, plus the vehicle link with telemetry.on_vehicle_link or without a GCS link).
"""
from __future__ import annotations

import logging

from daemon.safety import SEV_NOTICE, SEV_WARNING
from runtime.events import event
from wire.mavlink import Link, statustexts

log = logging.getLogger("rtd")


class LinkSet:
    def __init__(self, vehicle: Link, gcs: Link | None = None, telemetry_on_vehicle: bool = False):
        self.vehicle = vehicle
        self.gcs = gcs
        self.all: list[Link] = [vehicle] + ([gcs] if gcs is not None else [])
        self.telemetry_links: list[Link] = [gcs] if gcs is not None else []
        if telemetry_on_vehicle or not self.telemetry_links:
            self.telemetry_links.append(vehicle)
        self._st_id = 0
        self.mode_name = lambda: ""               # the loop sets it: safety mode for the link events

    def __iter__(self):
        return iter(self.all)

    def send_all(self, msg) -> None:
        for lk in self.all:
            lk.send(msg)

    def statustext(self, severity: int, text: str) -> None:
        """One STATUSTEXT (chunked beyond 50 characters, one id per text) on every link."""
        self._st_id = self._st_id % 65535 + 1
        for m in statustexts(severity, text, self._st_id):
            self.send_all(m)

    def send_telemetry(self, msgs) -> None:
        for lk in self.telemetry_links:
            if lk.has_peer:
                for m in msgs:
                    lk.send(m)

    def maintain(self) -> None:
        """Reopen lost stream links and report every change once."""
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

    def counters(self) -> dict:
        return {"bad_frames": {lk.name: dict(lk.rx_errors) for lk in self.all},
                "links": {lk.name: {"up": lk.up, "losses": lk.losses, "reopens": lk.reopens} for lk in self.all}}

    def close(self) -> None:
        for lk in self.all:
            lk.close()
