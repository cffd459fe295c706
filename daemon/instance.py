"""One rtd per vehicle link and per CAN bus: a lock file (flock) per resource in a run directory.

`instance_keys(cfg)` names what an rtd of `cfg` drives: its vehicle link (``vehicle udpout:127.0.0.1:14560``,
``vehicle serial:/dev/ttyACM0`` with the device's real path, ``vehicle tcp:...``; a ``udpin`` link on port 0
is nobody else's and has no key) and, with a CAN output, its bus (``can slcan:/dev/ttyACM0``): RawCommand
carries the commands of every ESC index of a bus, so two senders on one bus always conflict, whatever ESC
indices they drive. `InstanceLocks.acquire` takes an exclusive, non-blocking `fcntl.flock` on
``<run dir>/<key>.lock`` for each and writes our pid into it; a lock that is held raises `InstanceBusy`
(a `ConfigError`: rtd exits 2) naming the holder's pid. The kernel drops the locks when the process ends,
however it ends, so a stale file never blocks a start; files are never unlinked (unlinking a lock file
that another process has open would let two processes hold "the" lock).

Run directory: ``$RTD_RUN_DIR``, else ``$RUNTIME_DIRECTORY`` (systemd ``RuntimeDirectory=rtd``: /run/rtd),
else ``$XDG_RUNTIME_DIR/rtd``, else ``/tmp/rtd-<uid>``. Locks are per run directory: two rtd of different
users (or with different RTD_RUN_DIR) do not see each other's.
"""
from __future__ import annotations

import fcntl
import hashlib
import os
import re
from pathlib import Path

from vehicle.params import ConfigError

from wire.mavlink import parse_url

RUN_DIR_ENV = "RTD_RUN_DIR"


class InstanceBusy(ConfigError):
    """Another rtd holds the lock of a resource this one would drive."""

    def __init__(self, what: str, key: str, pid: int | None, path: Path):
        self.what, self.key, self.pid, self.path = what, key, pid, path
        holder = f"rtd pid {pid}" if pid else "another rtd"
        super().__init__(f"{what}: {key} is already driven by {holder} (lock {path}); one rtd per "
                         f"vehicle link and CAN bus")


def run_dir() -> Path:
    for var in (RUN_DIR_ENV, "RUNTIME_DIRECTORY"):
        v = os.environ.get(var, "").split(":")[0]
        if v:
            return Path(v)
    xdg = os.environ.get("XDG_RUNTIME_DIR")
    if xdg:
        return Path(xdg) / "rtd"
    return Path(f"/tmp/rtd-{os.getuid()}")


def _host(h: str) -> str:
    h = h.strip().lower()
    return "127.0.0.1" if h == "localhost" else h


def link_key(url: str, baud: int = 115200) -> str | None:
    """The resource a MAVLink link URL drives (None: nothing another rtd could share)."""
    u = parse_url(url, baud)
    if u.kind == "serial":
        return f"serial:{os.path.realpath(u.device)}"
    if u.kind == "udpin" and u.port == 0:
        return None
    return f"{u.kind}:{_host(u.host)}:{u.port}"


def can_key(bus_kwargs: dict) -> str:
    iface = str(bus_kwargs.get("interface", ""))
    ch = str(bus_kwargs.get("channel", ""))
    if ch.startswith("/"):
        ch = os.path.realpath(ch)
    elif "://" in ch:
        scheme, _, rest = ch.partition("://")
        host, sep, port = rest.rpartition(":")
        ch = f"{scheme}://{_host(host)}{sep}{port}" if sep else ch
    return f"{iface}:{ch}"


def instance_keys(cfg) -> list[tuple[str, str]]:
    """[(config key, resource key)] of what an rtd of `cfg` drives."""
    out = []
    k = link_key(cfg.links.vehicle, cfg.links.baud)
    if k is not None:
        out.append(("links.vehicle", f"vehicle {k}"))
    st = getattr(cfg, "can_settings", None)
    if cfg.output in ("can", "both") and st is not None:
        out.append(("can.channel", f"can {can_key(dict(st.bus_kwargs))}"))
    return out


def lock_path(directory: Path, key: str) -> Path:
    safe = re.sub(r"[^A-Za-z0-9._-]+", "_", key).strip("_")[:80]
    return directory / f"{safe}-{hashlib.sha1(key.encode()).hexdigest()[:8]}.lock"


def _holder(fd: int) -> int | None:
    try:
        os.lseek(fd, 0, os.SEEK_SET)
        return int(os.read(fd, 64).split()[0])
    except (OSError, ValueError, IndexError):
        return None


class InstanceLocks:
    """The locks of one rtd; held until `release` or the end of the process."""

    def __init__(self, directory: Path | None = None):
        self.dir = Path(directory) if directory is not None else run_dir()
        self.fds: list[int] = []
        self.paths: list[Path] = []

    def acquire(self, keys: list[tuple[str, str]]) -> "InstanceLocks":
        if not keys:
            return self
        try:
            self.dir.mkdir(mode=0o700, parents=True, exist_ok=True)
        except OSError as e:
            raise ConfigError(f"run directory {self.dir} ({RUN_DIR_ENV}): {e.strerror or e}") from None
        for what, key in keys:
            path = lock_path(self.dir, key)
            try:
                fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
            except OSError as e:
                self.release()
                raise ConfigError(f"{what}: cannot create lock {path}: {e.strerror or e}") from None
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                pid = _holder(fd)
                os.close(fd)
                self.release()
                raise InstanceBusy(what, key, pid, path) from None
            os.ftruncate(fd, 0)
            os.write(fd, f"{os.getpid()} {key}\n".encode())
            self.fds.append(fd)
            self.paths.append(path)
        return self

    def release(self) -> None:
        for fd in self.fds:
            try:
                os.close(fd)
            except OSError:
                pass
        self.fds, self.paths = [], []
