"""Where the project writes: the one policy for every file and folder it writes, its checks
and the only ways it opens, replaces and locks them (``docs/explanation/output-paths.md``).

The policy:

- an output file is a **new name or an existing regular file** (replaced or appended
  to); never a folder, a device, a FIFO or a socket;
- **a symbolic link is never an output file**: the last component of every path written is
  refused when it is a link (wherever it points, inside the folder or out of it); the
  folders on the way may be links (a ``results`` that links to a bigger disk is the
  user's choice);
- a folder the project writes into (a study's ``--out``) holds only regular files and
  folders: a link, device or FIFO anywhere in it is refused before the study starts;
- everything is checked **before anything starts** (:func:`check_file`,
  :func:`check_folder`, by ``lstat``: a FIFO is never opened to be checked) and again
  where the file is opened (:func:`open_file`: ``O_NOFOLLOW``, ``O_NONBLOCK`` and
  ``fstat``), so a name changed between the two is refused too and nothing ever hangs.

It also writes the header of the results pages the commands write (the docs' results pages
are copies): :func:`page_header`.
"""
from __future__ import annotations

import contextlib
import errno
import fcntl
import os
import shutil
import stat
import tempfile
from pathlib import Path

from cartpole.errors import InvalidValueError

__all__ = ["check_writable", "check_file", "check_folder", "open_file", "write_text",
           "replace", "published", "folder_lock", "FolderInUse", "LOCK_NAME",
           "check_room", "available_memory", "size_text", "count_text", "machine", "load_average",
           "page_header"]

_KINDS = ((stat.S_ISFIFO, "a FIFO"), (stat.S_ISCHR, "a character device"),
          (stat.S_ISBLK, "a block device"), (stat.S_ISSOCK, "a socket"),
          (stat.S_ISDIR, "a folder"), (stat.S_ISLNK, "a symbolic link"))
RULE = "an output is a new name or a regular file, never a link, folder, device or FIFO"


def _kind(mode: int) -> str | None:
    """What a file of ``mode`` is when it may not be written (None: a regular file)."""
    if stat.S_ISREG(mode):
        return None
    return next((what for test, what in _KINDS if test(mode)), "not a regular file")


def _refuse(name: str, path, what: str) -> InvalidValueError:
    hint = ("give a file name" if what == "a folder" else
            "give the link's target itself, or a new name" if what == "a symbolic link"
            else "give a regular file or a new name")
    return InvalidValueError(f"{name} {str(path)!r} is {what}: {hint} ({RULE})")



def machine() -> str:
    """The machine a results page was measured on, in a few words."""
    import platform

    return (f"{platform.system()} {platform.machine()}, {os.cpu_count()} CPUs, "
            f"Python {platform.python_version()}")


def count_text(n: int, noun: str) -> str:
    """``3 runs``, ``1 run``: a count and its noun, for the lines and pages people read."""
    return f"{n} {noun}{'' if n == 1 else 's'}"


def load_average() -> str:
    """This machine's load average over 1, 5 and 15 min, ``"0.5, 0.4, 2.0"`` (a results
    page says it, as other processes' load inflates every figure); ``"unknown"`` where the
    system does not tell."""
    try:
        return ", ".join(f"{v:.1f}" for v in os.getloadavg())
    except OSError:
        return "unknown"


def page_header(command: str, page: str) -> str:
    """The first line of a results page: the command that wrote it and the machine.

    ``page`` is the file the command wrote, which the docs' results page is a copy of.
    """
    return f"<!-- written by: {command}, on {machine()}; copied from {page} -->"



def check_writable(folder, name: str, path=None) -> None:
    """Refuse a ``folder`` that cannot be written to or created; creates nothing.

    Its nearest existing ancestor (``folder`` itself when it exists) must be a folder in
    which a file can be created. ``name`` (e.g. ``"--out"``) and ``path`` (default
    ``folder``) are what the message names.

    Raises
    ------
    InvalidValueError
    """
    path = folder if path is None else path
    ancestor = Path(os.path.abspath(folder))
    while not ancestor.exists():
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        raise InvalidValueError(f"{name} {str(path)!r} cannot be created: {str(ancestor)!r} "
                                "is a file, not a folder")
    try:                      # the real test (root passes os.access everywhere)
        with tempfile.TemporaryFile(dir=ancestor):
            pass
    except OSError:
        raise InvalidValueError(f"{name} {str(path)!r} cannot be written: folder "
                                f"{str(ancestor)!r} is not writable") from None


def check_file(path, name: str = "output") -> Path:
    """Refuse an output file that is not a new name or a writable regular file (a link, a
    folder, a device, a FIFO), or whose folder cannot be created; creates and opens nothing.

    Raises
    ------
    InvalidValueError
        Naming ``name`` (e.g. ``"--out"``), the path and what it is.
    """
    if not str(path).strip():
        raise InvalidValueError(f"{name} {str(path)!r} is not allowed: give a file name")
    path = Path(path)
    try:
        st = os.lstat(path)
    except (FileNotFoundError, NotADirectoryError):      # the folder check says why
        st = None
    except OSError as exc:
        raise InvalidValueError(f"{name} {str(path)!r} cannot be written ({exc.strerror})") from None
    if st is not None:
        what = _kind(st.st_mode)
        if what is not None:
            raise _refuse(name, path, what)
        if not os.access(path, os.W_OK):
            raise InvalidValueError(f"{name} {str(path)!r} is not writable")
    check_writable(path.parent, name, path)
    return path


def check_folder(path, name: str = "--out") -> Path:
    """Refuse an output folder that is a file, cannot be created, or holds anything but
    regular files and folders (a link, a device, a FIFO: it would be written through or
    replaced); creates nothing.

    Raises
    ------
    InvalidValueError
    """
    if not str(path).strip():
        raise InvalidValueError(f"{name} {str(path)!r} is not allowed: give a folder")
    path = Path(path)
    if path.exists() and not path.is_dir():
        what = _kind(os.stat(path).st_mode) or "a file"
        raise InvalidValueError(f"{name} {str(path)!r} is {what}: give a folder")
    if path.is_dir():
        for root, dirs, files in os.walk(path):     # links are not followed
            for entry in (*dirs, *files):
                inner = Path(root, entry)
                what = _kind(os.lstat(inner).st_mode)
                if what not in (None, "a folder"):
                    raise InvalidValueError(
                        f"{name} {str(path)!r} holds {str(inner)!r}, {what}: a folder the "
                        "project writes into holds only regular files and folders; remove "
                        f"it or choose another {name}")
    check_writable(path, name, path)
    return path


def open_file(path, mode: str = "w", name: str = "output", **kwargs):
    """``path`` open for writing (``mode`` ``"w"``, ``"a"``, ``"wb"`` or ``"ab"``; the
    other arguments are ``open``'s): created, or a regular file truncated (``w``) or
    appended to (``a``). A link as its last component, a FIFO, a device or a folder is
    refused, at once: the open never follows the link and never waits for a FIFO's reader.

    Raises
    ------
    InvalidValueError
        What the path is, when it is not allowed.
    OSError
        When it cannot be opened for another reason (no such folder, no permission).
    """
    if mode.rstrip("b") not in ("w", "a"):
        raise InvalidValueError(f"mode={mode!r} is not allowed: w, a, wb or ab")
    flags = (os.O_WRONLY | os.O_CREAT | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC
             | (os.O_APPEND if mode.startswith("a") else 0))
    try:
        fd = os.open(path, flags, 0o666)
    except OSError as exc:
        try:
            what = _kind(os.lstat(path).st_mode)
        except OSError:
            what = None
        if exc.errno in (errno.ELOOP, errno.ENXIO, errno.EISDIR, errno.ENODEV) and what:
            raise _refuse(name, path, what) from None
        raise
    try:
        st = os.fstat(fd)                # of the file opened, not of a name that may change
        what = _kind(st.st_mode)
        if what is not None:
            raise _refuse(name, path, what)
        if mode.startswith("w"):
            os.ftruncate(fd, 0)          # only now: a device or FIFO is never truncated
        fcntl.fcntl(fd, fcntl.F_SETFL, fcntl.fcntl(fd, fcntl.F_GETFL) & ~os.O_NONBLOCK)
        return os.fdopen(fd, mode, **kwargs)
    except BaseException:
        os.close(fd)
        raise


def write_text(path, text: str, name: str = "output") -> Path:
    """Write ``text`` to ``path`` through :func:`open_file`; returns ``path``."""
    with open_file(path, "w", name, encoding="utf-8") as f:
        f.write(text)
    return Path(path)


def replace(src, dst, name: str = "output") -> None:
    """``os.replace(src, dst)``, once ``dst`` is checked to be a new name or a regular
    file (a link there would be replaced by the file, a FIFO or device by a regular file)."""
    try:
        what = _kind(os.lstat(dst).st_mode)
    except FileNotFoundError:
        what = None
    if what is not None:
        raise _refuse(name, dst, what)
    os.replace(src, dst)


@contextlib.contextmanager
def published(path, name: str = "output"):
    """Write an output file under a temporary name, renamed to ``path`` only on success.

    Yields the temporary path (``.NAME.part`` beside ``path``, its folders created); on an
    exception it is removed, and so are the folders created for it, so ``path`` only ever
    holds a finished output (an earlier one is kept) and a failed run leaves nothing behind.
    Write it with :func:`open_file`.
    """
    path = Path(path)
    new = [d for d in (path.parent, *path.parent.parents) if not d.exists()]
    path.parent.mkdir(parents=True, exist_ok=True)
    part = path.with_name(f".{path.name}.part")
    try:
        yield part
    except BaseException:
        with contextlib.suppress(OSError):
            if stat.S_ISREG(os.lstat(part).st_mode):     # never another kind's name
                part.unlink()
        for folder in new:               # deepest first: a failed run leaves no empty folder
            with contextlib.suppress(OSError):
                folder.rmdir()
        raise
    replace(part, path, name)


# ---- one process at a time in a folder --------------------------------------------------

LOCK_NAME = ".lock"
_held: dict = {}                         # realpath -> [fd, depth]: this process's locks


class FolderInUse(InvalidValueError):
    """Another process holds the folder's lock; the message names the folder and its pid."""


@contextlib.contextmanager
def folder_lock(folder, name: str = "--out"):
    """Hold ``folder``'s lock (``fcntl.flock`` of ``folder/.lock``, with this pid in it) for
    the block; refuses at once, naming the folder and the other process, when another
    process holds it. Reentrant within a process. The lock goes with its process, however
    it ends (``kill -9`` too): a lock file left behind is taken over.

    ``folder`` is created if needed; a folder created here that holds nothing but the lock
    file at the end is removed again (a refused run leaves nothing).

    Raises
    ------
    FolderInUse
    """
    folder = Path(folder)
    key = os.path.realpath(folder)
    if key in _held:
        _held[key][1] += 1
        try:
            yield
        finally:
            _held[key][1] -= 1
        return
    created = not folder.exists()
    folder.mkdir(parents=True, exist_ok=True)
    lock = folder / LOCK_NAME
    while True:
        f = open_file(lock, "a", f"{name} lock file")
        try:
            fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            f.close()
            try:
                pid = lock.read_text().strip() or "unknown"
            except OSError:
                pid = "unknown"
            raise FolderInUse(f"{name} {str(folder)!r} is in use by another process (pid "
                              f"{pid}) that holds {str(lock)!r}: wait for it to end, or choose "
                              f"another {name}") from None
        try:                             # the name may have been removed meanwhile: again
            same = os.path.samestat(os.fstat(f.fileno()), os.lstat(lock))
        except FileNotFoundError:
            same = False
        if same:
            break
        f.close()
    try:
        f.truncate(0)
        f.write(f"{os.getpid()}\n")
        f.flush()
        _held[key] = [f, 1]
        yield
    finally:
        _held.pop(key, None)
        if created and [p.name for p in folder.iterdir()] == [LOCK_NAME]:
            lock.unlink()                # under the lock: no one else holds this file
            f.close()
            with contextlib.suppress(OSError):
                folder.rmdir()
        else:
            f.close()


# ---- the size of a run ------------------------------------------------------------------

def size_text(n: float) -> str:
    """``n`` bytes in words: ``82.0 GiB``."""
    for unit in ("B", "KiB", "MiB", "GiB", "TiB"):
        if abs(n) < 1024 or unit == "TiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024


def available_memory() -> int | None:
    """The memory this machine can still give a process [bytes] (Linux: ``MemAvailable``
    of ``/proc/meminfo``, else the free pages); None when it cannot be told."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None


def check_room(path, rows: int, row_bytes: int, memory: int | None = None,
               name: str = "--out", what: str = "the run") -> None:
    """Refuse a run whose output cannot fit: ``rows`` rows of at most ``row_bytes`` each
    in the free space of ``path``'s file system (``shutil.disk_usage`` of its nearest
    existing folder), and, when given, ``memory`` bytes in the memory available
    (:func:`available_memory`; checked first). Checked before the run starts; one line
    names the numbers and the limit.

    Raises
    ------
    InvalidValueError
    """
    if memory is not None:
        have = available_memory()
        if have is not None and memory > have:
            raise InvalidValueError(
                f"{what} cannot be held in memory: {rows:,} rows need {size_text(memory)}, "
                f"and this machine has {size_text(have)} available; give a shorter "
                "--stop-time or a longer --step, or run it through the FMUs (without "
                "--inprocess: streamed to the file)")
    need = rows * row_bytes
    folder = Path(os.path.abspath(path)).parent
    while not folder.exists():
        folder = folder.parent
    free = shutil.disk_usage(folder).free
    if need > free:
        raise InvalidValueError(
            f"{what} cannot be written: {rows:,} rows of up to {row_bytes} bytes make up to "
            f"{size_text(need)} for {name} {str(path)!r}, and its file system ({str(folder)!r}) "
            f"has {size_text(free)} free; give a shorter --stop-time or a longer --step")
