"""A results folder that one run holds: created, checked writable and locked before computing.

twin writes only inside the folder it is given (``--out``) and removes only
what it created there: its checkpoint folders carry a marker file
(:data:`MARKER`), and removing one deletes the files twin writes into it, and
the folder only if nothing else is left in it. A folder of the same name
without the marker is the user's: a run stops at once rather than touch it.

While a run writes, it holds an advisory lock (``fcntl.flock``) on
:data:`LOCK_NAME` in the folder; a second run into the same folder fails at
once with a message naming the first (its process id, host, start time and
command). The operating system drops the lock when a process dies, so a
killed run never leaves the folder locked; the lock file goes when the run ends.
"""

from __future__ import annotations

import fcntl
import os
import socket
import sys
import time
from pathlib import Path

from twin.errors import TwinError

LOCK_NAME = ".twin.lock"
MARKER = ".twin-checkpoint"
"""The file in each checkpoint folder twin writes, and the files twin writes beside it."""
CHECKPOINT_FILES = (MARKER, "state.json", "arrays.npz")


class ResultsError(TwinError, RuntimeError):
    """The results folder cannot be used: not writable, in use, or holding a folder not twin's."""


class ResultsFolder:
    """``with ResultsFolder(out):`` holds ``out`` for one run (see the module docstring)."""

    def __init__(self, path: str | Path, *, checkpoints: tuple[str, ...] = ()) -> None:
        self.path = Path(path)
        self.checkpoints = checkpoints
        """Names of the checkpoint folders the run will write (checked before it starts)."""
        self._fd: int | None = None

    def __enter__(self) -> "ResultsFolder":
        self.acquire()
        return self

    def __exit__(self, *exc) -> None:
        self.release()

    def acquire(self) -> None:
        out = self.path
        try:
            out.mkdir(parents=True, exist_ok=True)
        except FileExistsError:
            raise ResultsError(f"results folder {out}: a file of that name is in the way; "
                               "choose another --out") from None
        except OSError as exc:
            raise ResultsError(f"cannot create the results folder {out}: "
                               f"{exc.strerror or exc}; choose another --out") from None
        lock = out / LOCK_NAME
        for _ in range(10):
            try:
                fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o644)
            except OSError as exc:
                raise ResultsError(f"the results folder {out} is not writable: "
                                   f"{exc.strerror or exc}; choose another --out") from None
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                other = os.read(fd, 4096).decode("utf-8", "replace").strip() or "unknown"
                os.close(fd)
                raise ResultsError(f"the results folder {out} is in use by another twin run "
                                   f"({other}); wait for it to end or choose another "
                                   "--out") from None
            try:
                same = os.stat(lock).st_ino == os.fstat(fd).st_ino
            except FileNotFoundError:
                same = False
            if same:
                break
            os.close(fd)         # the other run removed the file as we opened it: again
        else:
            raise ResultsError(f"could not lock {lock}")
        self._fd = fd
        who = (f"pid {os.getpid()} on {socket.gethostname()}, started "
               f"{time.strftime('%Y-%m-%d %H:%M:%S')}: {' '.join(sys.argv)[:300]}")
        os.ftruncate(fd, 0)
        os.write(fd, who.encode("utf-8", "replace"))
        try:
            for name in self.checkpoints:
                require_own(out / name)
        except ResultsError:
            self.release()
            raise

    def release(self) -> None:
        if self._fd is None:
            return
        try:
            (self.path / LOCK_NAME).unlink(missing_ok=True)
        finally:
            os.close(self._fd)
            self._fd = None


def temp_beside(path: Path) -> tuple[int, Path]:
    """A new temporary file in ``path``'s folder to write ``path`` through (then
    ``os.replace``): its descriptor and name. Opened with mode 666 less the umask, as any new
    file is; ``tempfile.mkstemp`` makes 600, which the file would keep after the rename."""
    import secrets
    for _ in range(100):
        tmp = path.with_name(f".{path.name}.{secrets.token_hex(4)}.tmp")
        try:
            return os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666), tmp
        except FileExistsError:
            continue
    raise FileExistsError(f"no free temporary name beside {path}")


def is_own(folder: Path) -> bool:
    """Whether ``folder`` is a checkpoint folder twin wrote.

    It holds the marker file; or, written before there was one, nothing but
    ``state.json`` and ``arrays.npz``.
    """
    if (folder / MARKER).is_file():
        return True
    try:
        names = {p.name for p in folder.iterdir()}
    except OSError:
        return False
    return bool(names) and names <= set(CHECKPOINT_FILES[1:])


def require_own(folder: Path) -> None:
    """Stop unless ``folder`` is absent or twin's own."""
    if folder.exists() and not (folder.is_dir() and is_own(folder)):
        raise ResultsError(f"{folder} exists and was not written by twin (no {MARKER} "
                           "file in it); twin writes its checkpoints there and will not "
                           "touch it: move it away or choose another --out")


def remove_own(folder: Path) -> None:
    """Remove a checkpoint folder twin wrote: its files, and the folder if nothing else is left."""
    if not folder.is_dir() or not is_own(folder):
        return
    for name in CHECKPOINT_FILES[::-1]:       # the marker last: a half-removed folder stays twin's
        (folder / name).unlink(missing_ok=True)
    try:
        folder.rmdir()
    except OSError:
        pass                                  # something else is in it: not twin's to delete
