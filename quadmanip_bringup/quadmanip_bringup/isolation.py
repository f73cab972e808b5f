"""ROS 2 graph isolation: a private DDS domain id per run, discovery limited to this host.

Two runs (or two test sessions) on one machine must never hear each other. A domain id is taken by
holding an exclusive `flock` on a per-id lock file for as long as the run lives, so concurrent runs
pick different ids without any coordination service. Plain Python, no rclpy.
"""
from __future__ import annotations

import fcntl
import os
import random
import tempfile
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

# Fast DDS maps a domain id to UDP ports 7400 + 250 * id + ...; ids up to 101 stay in the port range
# that every RMW accepts with the default participant-id range. 0 is the ROS default: never used here.
DOMAIN_IDS = range(1, 101)
LOCK_DIR = Path(tempfile.gettempdir()) / "quadmanip-domains"


@dataclass
class DomainLease:
    """A held domain id. Keep the object alive for the run; `release()` (or process exit) frees it."""

    domain_id: int
    _fd: int

    def env(self, base: dict[str, str] | None = None) -> dict[str, str]:
        """An environment for child processes: this domain, localhost-only discovery."""
        env = dict(os.environ if base is None else base)
        env["ROS_DOMAIN_ID"] = str(self.domain_id)
        env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
        env.pop("ROS_LOCALHOST_ONLY", None)  # deprecated in Jazzy; the range above replaces it
        return env

    def apply(self) -> None:
        """Set this process's own environment (before rclpy.init) to the leased domain."""
        os.environ.update(self.env({}))

    @contextmanager
    def applied(self) -> Iterator["DomainLease"]:
        """:meth:`apply` for the ``with`` block; this process's ROS environment variables are as before
        afterwards."""
        keys = ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE", "ROS_LOCALHOST_ONLY")
        saved = {k: os.environ.get(k) for k in keys}
        self.apply()
        os.environ.pop("ROS_LOCALHOST_ONLY", None)
        try:
            yield self
        finally:
            restore_environ(saved)

    def release(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1


def restore_environ(saved: dict[str, str | None]) -> None:
    """Put this process's environment variables back as ``saved`` holds them (None: unset)."""
    for k, v in saved.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v


def acquire_domain(preferred: int | None = None, rng: random.Random | None = None) -> DomainLease:
    """Lease a free domain id (the `preferred` one if given and free). Raises RuntimeError if none is free."""
    LOCK_DIR.mkdir(parents=True, exist_ok=True)
    ids = list(DOMAIN_IDS)
    (rng or random.Random()).shuffle(ids)
    if preferred is not None:
        if preferred not in DOMAIN_IDS:
            raise ValueError(f"ROS domain id {preferred} outside the allowed range {DOMAIN_IDS.start}..{DOMAIN_IDS.stop - 1}")
        ids = [preferred]
    for domain_id in ids:
        fd = os.open(LOCK_DIR / f"{domain_id}.lock", os.O_CREAT | os.O_RDWR, 0o666)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            continue
        return DomainLease(domain_id, fd)
    raise RuntimeError("no free ROS domain id: another quadmanip run holds " +
                       (f"id {preferred}" if preferred is not None else "every id"))
