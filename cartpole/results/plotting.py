"""The one way the project makes a figure file: matplotlib without a display, the file
written, the figure closed (an open one keeps its memory until the process ends)."""
from __future__ import annotations

import contextlib

__all__ = ["pyplot", "save", "figure"]


def pyplot():
    """``matplotlib.pyplot`` on the Agg backend: figures need no display."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def save(fig, path, dpi: int):
    """Write ``fig`` to ``path`` at ``dpi`` (in the format its suffix names) and close it;
    returns ``path``. The file is opened by the output policy's
    :func:`~cartpole.results.outputs.open_file`."""
    from pathlib import Path

    from cartpole.results.outputs import open_file

    try:
        with open_file(path, "wb") as f:
            fig.savefig(f, dpi=dpi, format=Path(path).suffix.lstrip(".") or None)
    finally:
        pyplot().close(fig)
    return path


@contextlib.contextmanager
def figure(path, dpi: int, *args, **kwargs):
    """``with figure(path, dpi, nrows, ncols, figsize=...) as (fig, axes):`` draw; on leaving
    the block the figure is saved to ``path`` and closed (closed only, on an error).

    ``args`` and ``kwargs`` are those of ``matplotlib.pyplot.subplots``.
    """
    plt = pyplot()
    fig, axes = plt.subplots(*args, **kwargs)
    try:
        yield fig, axes
    except BaseException:
        plt.close(fig)
        raise
    save(fig, path, dpi)
