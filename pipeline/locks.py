"""Per-key locks that hold across processes and across machines sharing one filesystem (NFS).

A lock is a file created with O_CREAT | O_EXCL (atomic on local filesystems and NFSv3+), holding
its owner (host, pid namespace, pid, process start time, a random token). The holder touches it
every HEARTBEAT seconds. A lock is stale when its holder is known dead (same host and pid
namespace, pid gone or reused) or, from elsewhere, when its heartbeat is older than STALE_AFTER.
Containers (Ray nodes, say) can share a host name without sharing pids: the pid namespace and
boot id tell them apart. Stale locks are broken under a short-lived break lock so two breakers
cannot remove a fresh lock by mistake.
"""

from __future__ import annotations

import contextlib
import json
import os
import socket
import threading
import time
import uuid
from pathlib import Path

HEARTBEAT = 5.0
STALE_AFTER = 60.0
HOST = socket.gethostname()


def _pid_namespace() -> str:
    """This machine's boot id and this process's pid namespace ('' where unknown): pids of two
    processes are comparable only when both match."""
    try:
        boot = Path("/proc/sys/kernel/random/boot_id").read_text().strip()
        return f"{boot}/{os.readlink('/proc/self/ns/pid')}"
    except OSError:
        return ""


PID_NAMESPACE = _pid_namespace()


def _process_start(pid: int) -> str:
    """An identifier of a process's start (Linux: field 22 of /proc/pid/stat), '' if unknown."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[19]
    except (OSError, IndexError):
        return ""


def _alive(pid: int, start: str) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return not start or _process_start(pid) in ("", start)


class LockTimeout(TimeoutError):
    pass


class _Heartbeat:
    """One thread per process touches every lock it holds each HEARTBEAT seconds."""

    def __init__(self) -> None:
        self.held: set[Path] = set()
        self.guard = threading.Lock()
        self.thread: threading.Thread | None = None

    def add(self, path: Path) -> None:
        with self.guard:
            self.held.add(path)
            if self.thread is None or not self.thread.is_alive():
                self.thread = threading.Thread(target=self._run, daemon=True,
                                               name="gloss-lock-heartbeat")
                self.thread.start()

    def discard(self, path: Path) -> None:
        with self.guard:
            self.held.discard(path)

    def _run(self) -> None:
        while True:
            time.sleep(HEARTBEAT)
            with self.guard:
                paths = list(self.held)
            for path in paths:
                with contextlib.suppress(OSError):
                    os.utime(path)


_heartbeat = _Heartbeat()


class FileLock:
    """`with FileLock(path): ...` — blocks until acquired; `timeout=None` waits forever."""

    def __init__(self, path: Path, timeout: float | None = None, poll: float = 0.05):
        self.path = Path(path)
        self.timeout, self.poll = timeout, poll
        self.token = uuid.uuid4().hex

    def _owner(self) -> dict:
        pid = os.getpid()
        return {"host": HOST, "pidns": PID_NAMESPACE, "pid": pid, "start": _process_start(pid),
                "token": self.token}

    def try_acquire(self) -> bool:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            return False
        with os.fdopen(fd, "w") as f:
            json.dump(self._owner(), f)
        _heartbeat.add(self.path)
        return True

    def acquire(self) -> None:
        deadline = None if self.timeout is None else time.monotonic() + self.timeout
        delay = self.poll
        while not self.try_acquire():
            if self.is_stale():
                self._break()
                continue
            if deadline is not None and time.monotonic() > deadline:
                raise LockTimeout(f"could not lock {self.path} within {self.timeout} s")
            time.sleep(delay)
            delay = min(delay * 1.5, 1.0)

    def release(self) -> None:
        _heartbeat.discard(self.path)
        try:
            if json.loads(self.path.read_text()).get("token") == self.token:
                self.path.unlink()
        except (OSError, ValueError):
            pass

    def is_stale(self) -> bool:
        try:
            st = self.path.stat()
            owner = json.loads(self.path.read_text())
        except FileNotFoundError:
            return False
        except (OSError, ValueError):
            # Being written right now, or garbage: stale only once its heartbeat is old.
            try:
                return time.time() - self.path.stat().st_mtime > STALE_AFTER
            except FileNotFoundError:
                return False
        if owner.get("host") == HOST and owner.get("pidns", PID_NAMESPACE) == PID_NAMESPACE:
            return not _alive(int(owner.get("pid", -1)), owner.get("start", ""))
        return time.time() - st.st_mtime > STALE_AFTER

    def _break(self) -> None:
        """Remove a stale lock, holding the break lock so a fresh lock is never removed."""
        breaker = self.path.with_name(self.path.name + ".break")
        try:
            fd = os.open(breaker, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            try:  # a breaker that died within this tiny window
                if time.time() - breaker.stat().st_mtime > STALE_AFTER:
                    breaker.unlink()
            except FileNotFoundError:
                pass
            time.sleep(self.poll)
            return
        os.close(fd)
        try:
            if self.is_stale():
                self.path.unlink(missing_ok=True)
        finally:
            breaker.unlink(missing_ok=True)

    def __enter__(self) -> FileLock:
        self.acquire()
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()
