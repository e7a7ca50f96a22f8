"""Exclusive locks between processes (and hosts sharing a folder): `fcntl.flock` on a lock file that
names its holder and exists only while held.

The holder writes "PID <pid> on <host> since <UTC time> (<program>)" into the file, so a second
process that cannot take the lock says who holds it. The holder removes the file when it
releases the lock; a process that locked the file just before it was removed notices (the path no
longer names the inode it holds) and tries again. A killed holder's lock is released by the kernel;
its file stays behind and the next holder takes it over. On NFS, Linux maps flock onto POSIX
byte-range locks, which the NFS lock manager shares between clients.
"""
from __future__ import annotations

import contextlib
import datetime
import fcntl
import os
import socket
import sys
import time
from pathlib import Path
from typing import Iterator


class LockHeld(RuntimeError):
    """Another process held the lock for longer than the caller would wait (the message names it)."""

    def __init__(self, message: str, holder: str):
        super().__init__(message)
        self.holder = holder


class LockUnavailable(RuntimeError):
    """The lock file cannot be created (read-only or missing folder)."""


def holder_line() -> str:
    stamp = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")
    return f"PID {os.getpid()} on {socket.gethostname()} since {stamp} ({os.path.basename(sys.argv[0]) or 'python'})"


@contextlib.contextmanager
def exclusive(path: str | os.PathLike, wait_s: float, what: str) -> Iterator[None]:
    """Hold the lock `path` (created if missing); after `wait_s` seconds of another holder, LockHeld
    naming `what` and the holder."""
    path = Path(path)
    handle = _acquire(path, wait_s, what)
    try:
        yield
    finally:
        try:
            os.unlink(path)
        except FileNotFoundError:
            pass
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)
            handle.close()


def _acquire(path: Path, wait_s: float, what: str):
    deadline = time.monotonic() + max(0.0, wait_s)
    while True:
        try:
            handle = open(path, "a+")
        except OSError as error:
            raise LockUnavailable(f"{path}: cannot create the lock file of {what} ({error.strerror})") from None
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            handle.seek(0)
            holder = handle.read().strip() or "unknown PID"
            handle.close()
            if time.monotonic() >= deadline:
                raise LockHeld(f"{what}: another process holds its lock ({holder}); waited {wait_s:g} s. Wait "
                               f"for it to finish, or remove {path} if that process is gone", holder) from None
            time.sleep(0.05)
            continue
        try:
            same = os.stat(path).st_ino == os.fstat(handle.fileno()).st_ino
        except FileNotFoundError:
            same = False
        if not same:  # released and removed by the previous holder between our open and our lock
            handle.close()
            continue
        handle.seek(0)
        handle.truncate()
        handle.write(holder_line() + "\n")
        handle.flush()
        return handle
