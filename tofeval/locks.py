"""One writer per output: an advisory lock that two tofeval commands writing into the same output
(two ``tofeval run`` into one results folder, two ``simulate-set`` or ``fuse`` onto one path)
cannot both hold.

The lock is an exclusive ``flock`` on a small hidden file beside the output (inside a results
folder, ``OUT/<experiment>/.lock``; beside a set folder or a cloud, ``.<name>.lock``). The kernel
releases it when its process ends, however it ends (``kill -9`` included), so a lock file left
behind by a dead process is simply taken by the next command: no stale-lock cleanup, no guessing
from pids. The file holds its holder's pid, host and command, which the refusal names::

    OUT/sweep: another tofeval run (pid 1234) is writing here; wait for it or use another --out

A holder removes the file when it is done, while still holding the lock; whoever locked the
removed file meanwhile sees that the path no longer names it and tries again, so two processes
never believe they hold one lock. Within one thread the lock is re-entrant (the command line
takes it before it starts workers, the library again around the writing); another thread of the
same process is refused, or waits, as another process would be.

On a file system without ``flock`` (``ENOLCK``, ``EOPNOTSUPP``) the command runs unlocked. A
process that forks without exec shares the lock with its children (the executors spawn).
"""

from __future__ import annotations

import contextlib
import datetime as dt
import errno
import fcntl
import json
import os
import socket
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

from tofeval.errors import InputError

#: the lock file inside a results folder (``OUT/<experiment>/.lock``)
LOCK_NAME = ".lock"
_NO_FLOCK = {errno.ENOLCK, errno.EOPNOTSUPP, errno.ENOSYS, errno.EINVAL}
_HELD: dict[str, list] = {}  # lock file -> [fd or None, depth, owner thread id, its command]
#: guards _HELD; notified when a lock is released (threads of this process that wait for it)
_HELD_CHANGED = threading.Condition()


class OutputBusy(InputError):
    """Another live tofeval process holds the output's lock (exit 2: use another --out)."""

    def __init__(self, source: object, field: str | None, message: str,
                 holder: dict | None = None) -> None:
        super().__init__(source, field, message)
        self.holder = holder or {}


def folder_lock(folder: str | Path, command: str, *, wait: bool = False,
                on_wait: Callable[[str], None] | None = None):
    """Hold ``folder/.lock`` (the folder is created if needed): a context manager.

    ``command`` (``"run"``) is recorded for the message another process gets. ``wait``: block
    until the holder is done (``on_wait(line)`` is told once who it waits for) instead of
    raising :class:`OutputBusy`.
    """
    folder = Path(folder)
    return _hold(folder / LOCK_NAME, folder, command, wait=wait, on_wait=on_wait)


def output_lock(path: str | Path, command: str, *, wait: bool = False,
                on_wait: Callable[[str], None] | None = None):
    """Hold ``.<name>.lock`` beside ``path`` (a set folder or a file that is being written):
    see :func:`folder_lock`."""
    path = Path(path)
    return _hold(path.parent / f".{path.name}.lock", path, command, wait=wait, on_wait=on_wait)


def _holder_text(holder: dict) -> str:
    """``tofeval run (pid 1234)``, with the host when it is another machine's."""
    cmd = holder.get("command") or "command"
    pid = holder.get("pid")
    who = f"pid {pid}" if pid is not None else "pid unknown"
    host = holder.get("host")
    if host and host != socket.gethostname():
        who += f" on {host}"
    return f"tofeval {cmd} ({who})"


def _read_holder(fd: int, patience_s: float = 1.0) -> dict:
    """The holder's record (written just after it locked: read again briefly while empty)."""
    deadline = time.monotonic() + patience_s
    while True:
        try:
            data = os.pread(fd, 4096, 0)
            got = json.loads(data.decode("utf-8")) if data.strip() else None
        except (OSError, ValueError):
            got = None
        if isinstance(got, dict) or time.monotonic() > deadline:
            return got if isinstance(got, dict) else {}
        time.sleep(0.02)


def _made_dirs(folder: Path) -> list[Path]:
    """Create ``folder`` and its missing parents; the ones created, innermost first."""
    missing = []
    p = folder
    while not p.exists() and p != p.parent:
        missing.append(p)
        p = p.parent
    if folder.exists() and not folder.is_dir():
        raise InputError(folder, None, "exists and is not a folder")
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        raise InputError(folder, None, "exists and is not a folder") from None
    except OSError as e:
        from tofeval.io import write_error

        raise write_error(folder, e) from None
    return missing


def _open(lock_path: Path) -> int:
    """The lock file, created if need be; read-only when it is another user's (flock does not
    need write access, the holder's record is then not written)."""
    try:
        return os.open(lock_path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o666)
    except PermissionError:
        return os.open(lock_path, os.O_RDONLY | os.O_CLOEXEC)


def _acquire(lock_path: Path, shown: Path, command: str, *, wait: bool,
             on_wait: Callable[[str], None] | None) -> int | None:
    """The locked file's descriptor (its record written), or None where flock is unsupported."""
    from tofeval.io import write_error

    told = False
    missing = 0
    while True:
        try:
            fd = _open(lock_path)
        except FileNotFoundError as e:  # its folder removed by a holder that had made it: again
            missing += 1
            if missing > 5:
                raise write_error(shown, e) from None
            _made_dirs(lock_path.parent)
            continue
        except OSError as e:  # a read-only or full folder: the command could not write anyway
            raise write_error(shown, e) from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as e:
            if e.errno in _NO_FLOCK:
                os.close(fd)
                return None
            if e.errno not in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                os.close(fd)
                raise
            holder = _read_holder(fd)
            os.close(fd)
            if not wait:
                hint = "wait for it (--wait)" if command == "run" else "wait for it"
                raise OutputBusy(shown, None, f"another {_holder_text(holder)} is writing "
                                 f"here; {hint} or use another --out", holder) from None
            if not told and on_wait is not None:
                on_wait(f"{shown}: waiting for {_holder_text(holder)} to finish writing here")
                told = True
            time.sleep(0.2)
            continue
        try:  # still the file at lock_path? (a holder removes it on release, while holding it)
            st = os.stat(lock_path)
            same = (st.st_ino, st.st_dev) == (os.fstat(fd).st_ino, os.fstat(fd).st_dev)
        except FileNotFoundError:
            same = False
        if not same:
            os.close(fd)
            continue
        record = {"pid": os.getpid(), "host": socket.gethostname(), "command": command,
                  "argv": sys.argv, "since": dt.datetime.now(dt.UTC).isoformat(
                      timespec="seconds")}
        data = (json.dumps(record) + "\n").encode("utf-8")
        try:
            os.ftruncate(fd, 0)
            os.pwrite(fd, data, 0)
        except OSError:  # full disk: the lock holds all the same, the message says less
            pass
        return fd


def _in_process(key: str, shown: Path, command: str, *, wait: bool,
                on_wait: Callable[[str], None] | None) -> bool:
    """Settle the lock among this process's threads: True when this thread holds it already
    (re-entrant: its depth counted), False when no thread does and this one may take it.
    Another thread's lock refuses (``OutputBusy``) or, with ``wait``, waits for its release."""
    me = threading.get_ident()
    told = False
    with _HELD_CHANGED:
        while True:
            entry = _HELD.get(key)
            if entry is None:
                _HELD[key] = [None, 0, me, command]  # reserved: other threads wait for it
                return False
            if entry[2] == me:
                entry[1] += 1
                return True
            holder = {"pid": os.getpid(), "host": socket.gethostname(), "command": entry[3]}
            line = f"another thread of this process ({_holder_text(holder)}) is writing here"
            if not wait:
                raise OutputBusy(shown, None, f"{line}; wait for it or use another --out", holder)
            if not told and on_wait is not None:
                on_wait(f"{shown}: waiting: {line}")
                told = True
            _HELD_CHANGED.wait()


def _release(key: str) -> None:
    with _HELD_CHANGED:
        del _HELD[key]
        _HELD_CHANGED.notify_all()


@contextlib.contextmanager
def _hold(lock_path: Path, shown: Path, command: str, *, wait: bool,
          on_wait: Callable[[str], None] | None) -> Iterator[None]:
    key = os.path.realpath(lock_path.parent) + os.sep + lock_path.name
    if _in_process(key, shown, command, wait=wait, on_wait=on_wait):  # this thread's: re-entrant
        try:
            yield
        finally:
            with _HELD_CHANGED:
                _HELD[key][1] -= 1
        return
    try:
        made = _made_dirs(lock_path.parent)
        try:
            fd = _acquire(lock_path, shown, command, wait=wait, on_wait=on_wait)
        except BaseException:
            _remove_dirs(made)
            raise
    except BaseException:
        _release(key)
        raise
    with _HELD_CHANGED:
        _HELD[key][:2] = [fd, 1]
    try:
        yield
    finally:
        try:
            if fd is not None:
                with contextlib.suppress(OSError):
                    os.unlink(lock_path)  # while still locked: see the module docstring
                os.close(fd)
            _remove_dirs(made)
        finally:
            _release(key)


def _remove_dirs(made: list[Path]) -> None:
    """Remove the folders the lock created if nothing else was put there."""
    for d in made:
        try:
            d.rmdir()
        except OSError:
            return


__all__ = ["LOCK_NAME", "OutputBusy", "folder_lock", "output_lock"]
