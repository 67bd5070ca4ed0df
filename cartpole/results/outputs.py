"""Where a run writes: the one check that an output folder can be made and written to."""
from __future__ import annotations

import os
import tempfile
from pathlib import Path

from cartpole.errors import InvalidValueError

__all__ = ["check_writable"]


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
