"""Private temporary folders that outlive no process: what a killed one left is removed.

A process removes its folders at exit (``atexit``, a worker plugin's teardown), but
``kill -9`` or a crash leaves them in the temporary directory. So each folder's name
carries its process id, and making a new one first removes those of processes that are
gone (this user's only: another user's folder is not ours to judge).
"""
from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

__all__ = ["private_folder", "remove_stale"]


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:       # another user's process
        return True
    return True


def remove_stale(prefix: str) -> list[str]:
    """Remove the folders ``{prefix}{pid}_*`` of the temporary directory whose process has
    ended and which this user owns; returns the ones removed."""
    removed = []
    root = Path(tempfile.gettempdir())
    uid = os.getuid() if hasattr(os, "getuid") else None
    for folder in root.glob(f"{prefix}*_*"):
        pid = folder.name[len(prefix):].split("_", 1)[0]
        if not pid.isdigit() or int(pid) == os.getpid() or _alive(int(pid)):
            continue
        try:
            st = folder.lstat()
        except OSError:
            continue
        if not folder.is_dir() or folder.is_symlink() or (uid is not None and st.st_uid != uid):
            continue
        shutil.rmtree(folder, ignore_errors=True)
        removed.append(str(folder))
    return removed


def private_folder(prefix: str) -> str:
    """A new folder ``{prefix}{pid}_XXXX`` of mode 0700 in the temporary directory, after
    removing what ended processes left under that prefix."""
    remove_stale(prefix)
    return tempfile.mkdtemp(prefix=f"{prefix}{os.getpid()}_")
