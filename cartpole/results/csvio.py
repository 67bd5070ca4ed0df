"""The one CSV reader and writer of the project's tables.

Every CSV the project writes has a header of bare column names (their units are in
``docs/data.md`` and the ``csv-metadata.json`` beside it) and one row a line; floats are
written with ``repr``, so they read back to the same bits. What the readers pass over is
the same everywhere: a torn last line (a crash in the middle of a write: fewer or more
cells than the header) and a comment row (first cell ``#``, the HIL log's notes).
"""
from __future__ import annotations

import contextlib
import csv
from pathlib import Path
from cartpole.errors import InvalidValueError
from cartpole.results.outputs import open_file, replace

__all__ = ["cells", "write_rows", "appender", "read_rows", "iter_columns", "read_columns"]


def cells(values) -> list:
    """The cells of a row: floats at full precision (``repr``), anything else as ``str``."""
    return [repr(v) if isinstance(v, float) else v for v in values]


def _dict_cells(fields, row: dict) -> list:
    return cells(row.get(name, "") for name in fields)


def write_rows(path, fields, rows, atomic: bool = False) -> None:
    """Write ``rows`` (dicts, or sequences in the order of ``fields``) under a header.

    ``atomic``: write ``.NAME.part`` beside ``path`` and rename it at the end, so a
    failure leaves an earlier ``path`` as it was.
    """
    path = Path(path)
    target = path.with_name(f".{path.name}.part") if atomic else path
    try:
        with open_file(target, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(fields)
            for row in rows:
                w.writerow(_dict_cells(fields, row) if isinstance(row, dict) else cells(row))
        if atomic:
            replace(target, path)
    finally:
        if atomic and target.is_file() and not target.is_symlink():
            target.unlink()


@contextlib.contextmanager
def appender(path, fields):
    """Append rows to ``path`` as they come; yields ``add(row)`` (a dict), flushed each time.

    The header is written when the file is new or empty.
    """
    path = Path(path)
    with open_file(path, "a", newline="") as f:
        w = csv.writer(f)
        if f.tell() == 0:                 # new or empty: of the file opened, not a name
            w.writerow(fields)

        def add(row: dict) -> None:
            w.writerow(_dict_cells(fields, row))
            f.flush()                     # a crash loses at most the row being written
        yield add


def _rows(path):
    """``(header, row)`` of every complete, non-comment row of ``path``."""
    with open(path, newline="") as f:
        reader = csv.reader(f)
        header = next(reader, None)
        if header is None:
            return
        for row in reader:
            if not row or row[0] == "#" or len(row) != len(header):
                continue                  # a comment, or a torn line
            yield header, row


def read_rows(path, types: dict | None = None) -> list[dict]:
    """The complete rows of ``path`` as dicts, each cell converted by ``types[column]``
    (a callable; a column not in ``types`` stays a string)."""
    types = types or {}
    return [{name: types[name](cell) if name in types else cell
             for name, cell in zip(header, row)} for header, row in _rows(path)]


def iter_columns(path, columns):
    """The cells (strings) of ``columns`` of each complete row of ``path``, a tuple a row, as
    they are read: a long file is never held whole.

    Raises
    ------
    ValueError
        If a column asked for is not in the header.
    """
    with open(path, newline="") as f:
        header = next(csv.reader(f), [])
    missing = [c for c in columns if c not in header]
    if missing:
        raise InvalidValueError(f"{path}: column {missing[0]!r} is not in its header: it has "
                         f"{', '.join(header)}")
    picks = [header.index(name) for name in columns]
    for _, row in _rows(path):
        yield tuple(row[i] for i in picks)


def read_columns(path, columns=None, types: dict | None = None, default=float) -> dict:
    """The complete rows of ``path`` as ``{column: list}``, for ``columns`` (all by default).

    Each cell is converted by ``types[column]``, else by ``default``.

    Raises
    ------
    ValueError
        If a column asked for is not in the header.
    """
    types = types or {}
    if columns is None:
        with open(path, newline="") as f:
            columns = next(csv.reader(f), [])
    columns = list(columns)
    out = {name: [] for name in columns}
    picks = [(types.get(name, default), out[name].append) for name in columns]
    for cells_ in iter_columns(path, columns):
        for cell, (convert, append) in zip(cells_, picks):
            append(convert(cell))
    return out
