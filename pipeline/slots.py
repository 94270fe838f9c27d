"""The machine's CPU slot table, shared by every gloss process on the machine.

Two `gloss run`s side by side would each size their thread pools to every CPU and slow each
other down. Instead each driver takes CPU slots from one table before it submits a run and gives
them back when the run ends; a run needs min(its stage's cpus, --jobs, GLOSS_MACHINE_SLOTS) slots,
gets all of them or none, and runs with that many threads.

Design, chosen for being the simplest that survives any crash:

- One lock file per slot (`slot-0` ... `slot-{N-1}` in $GLOSS_SLOT_DIR, by default
  `<temp dir>/gloss-slots-<uid>`), held with `fcntl.flock` by the driver for the run's lifetime.
  The kernel drops a process's flocks when it dies, however it dies (SIGKILL included), so the
  slots of a dead driver come free by themselves: no holder records to check for staleness, no
  reused pids to tell apart. The holder writes its pid into the slot file, read only to say who
  holds the slots a waiter wants.
- Waiting is first come, first served: a driver that cannot get its slots joins a line (it holds
  the flock of a file `wait-<time joined>-<pid>-...`), and a driver takes slots only when no
  living waiter joined before it. Without the line a run needing two slots could wait as long as
  other drivers kept starting one-slot runs. Only the first waiter takes slots, so no two
  drivers can each hold part of what the other waits for. The file of a waiter that died is
  unlocked, and removed by the next driver that reads the line.
- The folder must be on a local filesystem: the table is per machine (flock on NFS may span
  machines). Drivers with different GLOSS_MACHINE_SLOTS each use their first N slots, so
  together they never hold more than the largest setting.

The Ray executor is outside the table: Ray schedules runs by its own resources.
"""

from __future__ import annotations

import fcntl
import os
import tempfile
import threading
import time
import uuid
from collections import Counter
from collections.abc import Mapping
from pathlib import Path

MACHINE_SLOTS_ENV = "GLOSS_MACHINE_SLOTS"
SLOT_DIR_ENV = "GLOSS_SLOT_DIR"


class SlotSettingError(ValueError):
    """A bad GLOSS_MACHINE_SLOTS or an unusable GLOSS_SLOT_DIR."""


def machine_slots(environ: Mapping[str, str] = os.environ) -> int:
    """The CPU slots all gloss processes on this machine share: $GLOSS_MACHINE_SLOTS, else every
    CPU."""
    text = environ.get(MACHINE_SLOTS_ENV, "").strip()
    if not text:
        return os.cpu_count() or 1
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise SlotSettingError(
            f"{MACHINE_SLOTS_ENV}={text!r} is not a number of CPU slots: set it to a whole number "
            f"of at least 1 (the CPUs all gloss processes on this machine share), or unset it to "
            f"use every CPU ({os.cpu_count() or 1})")
    return value


def slot_dir(environ: Mapping[str, str] = os.environ) -> Path:
    """The table's folder: $GLOSS_SLOT_DIR, else one per user in the system's temp folder."""
    return Path(environ.get(SLOT_DIR_ENV) or
                Path(tempfile.gettempdir()) / f"gloss-slots-{os.getuid()}")


class SlotGrant:
    """The slots one run holds; `release()` gives them back (the kernel does if we die). It may
    be called more than once and from any thread (the callback of the run's future)."""

    def __init__(self, fds: list[int]):
        self._fds = fds
        self._guard = threading.Lock()

    @property
    def count(self) -> int:
        return len(self._fds)

    def release(self) -> None:
        with self._guard:
            fds, self._fds = self._fds, []
        for fd in fds:  # closing our only descriptor of a slot file drops its flock
            os.close(fd)


class SlotTable:
    """The first `size` slots of the table in `folder`.

    `try_acquire(count)` never blocks: it returns a grant, or None and joins the line; after None,
    `holders` (pid -> slots held by other processes; pid 0 while not yet written) and
    `first_waiter` (the pid of a waiter ahead of us, if any) say what is in the way. Two tables
    in one process compete like two processes: each opens its own descriptors.
    """

    def __init__(self, size: int, folder: Path):
        if size < 1:
            raise SlotSettingError(f"a slot table needs at least 1 slot, got {size}")
        self.size, self.folder = size, Path(folder)
        try:
            self.folder.mkdir(parents=True, exist_ok=True, mode=0o700)
            os.close(self._open("slot-0"))
        except OSError as exc:
            raise SlotSettingError(
                f"cannot use {self.folder} for the machine's CPU slot table ({exc.strerror}): set "
                f"{SLOT_DIR_ENV} to a folder of your own on a local filesystem") from exc
        self._place: tuple[str, int] | None = None  # (file name, descriptor) while in line
        self.holders: Counter[int] = Counter()
        self.first_waiter: int | None = None

    @classmethod
    def from_env(cls, environ: Mapping[str, str] = os.environ) -> SlotTable:
        return cls(machine_slots(environ), slot_dir(environ))

    def try_acquire(self, count: int) -> SlotGrant | None:
        """`count` slots (1 to `size`) for one run, or None when they are not free now or
        another driver waits first; ask again later (this table keeps its place in line)."""
        if not 1 <= count <= self.size:
            raise ValueError(f"a run can take 1 to {self.size} slots, not {count}")
        ahead = self._waiters_ahead()
        self.first_waiter = ahead[0] if ahead else None
        self.holders = Counter()
        taken: list[int] = []
        for index in range(self.size):
            fd = self._open(f"slot-{index}")
            if not _lock(fd):
                if (pid := _holder(fd)) != os.getpid():
                    self.holders[pid] += 1
                os.close(fd)
            elif ahead:  # not our turn: only looking who holds what
                os.close(fd)
            else:
                os.ftruncate(fd, 0)
                os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
                taken.append(fd)
                if len(taken) == count:
                    self.stop_waiting()
                    return SlotGrant(taken)
        for fd in taken:
            os.close(fd)
        self._join_line()
        return None

    def stop_waiting(self) -> None:
        """Leave the line (the driver no longer waits for slots: it got them, or it stops)."""
        if self._place is not None:
            name, fd = self._place
            (self.folder / name).unlink(missing_ok=True)
            os.close(fd)
            self._place = None

    def waiting_line(self, count: int) -> str:
        """Why `try_acquire(count)` returned None, for the display, e.g. 'waiting for 2 CPU
        slots: 2 of 4 held by other gloss processes (pid 1234)'."""
        line = f"waiting for {count} CPU slot{'s' if count > 1 else ''}"
        if self.holders:
            pids = ", ".join(str(p) for p in sorted(self.holders) if p)
            line += (f": {sum(self.holders.values())} of {self.size} held by other gloss "
                     f"processes" + (f" (pid {pids})" if pids else ""))
        if self.first_waiter is not None:
            line += f"; gloss process {self.first_waiter} is waiting first"
        return line

    def _waiters_ahead(self) -> list[int]:
        """The pids of the living waiters that joined the line before us, oldest first; files
        of dead waiters are removed."""
        ahead = []
        for name in sorted(p.name for p in self.folder.glob("wait-*")):
            if self._place is not None and name == self._place[0]:
                break
            try:
                fd = self._open(name, create=False)
            except FileNotFoundError:  # it left the line meanwhile
                continue
            if _lock(fd):  # nobody holds it: its waiter died
                (self.folder / name).unlink(missing_ok=True)
            else:
                ahead.append(int(name.split("-")[2]))
            os.close(fd)
        return ahead

    def _join_line(self) -> None:
        """Take a place at the end of the line (once): the file is locked before it is named
        `wait-*`, so no reader ever takes a living waiter's file for a dead one's."""
        if self._place is not None:
            return
        token = uuid.uuid4().hex[:12]
        joining = self.folder / f"joining-{token}"
        fd = os.open(joining, os.O_RDWR | os.O_CREAT | os.O_EXCL | os.O_CLOEXEC, 0o600)
        fcntl.flock(fd, fcntl.LOCK_EX)
        name = f"wait-{time.time_ns():020d}-{os.getpid()}-{token}"
        os.rename(joining, self.folder / name)
        self._place = (name, fd)

    def _open(self, name: str, create: bool = True) -> int:
        flags = os.O_RDWR | os.O_CLOEXEC | (os.O_CREAT if create else 0)
        return os.open(self.folder / name, flags, 0o600)


def _lock(fd: int) -> bool:
    """Take the flock of `fd` if no other descriptor holds it."""
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        return False
    return True


def _holder(fd: int) -> int:
    """The pid written in a slot file (0 while its holder has not written it yet)."""
    text = os.pread(fd, 32, 0).decode(errors="replace").strip()
    return int(text) if text.isdigit() else 0
