"""Debian's headless Chromium on a page: the benchmark's attached browser and the tests'.

:func:`chromium_flags` are the flags every headless use here takes (no sandbox for
root, no GPU, nothing fetched from the network, a fresh profile); :func:`open_headless`
starts the browser on a URL as a plain process (no driver: the page runs its script
until the process is ended).
"""
from __future__ import annotations

import shutil
import subprocess

__all__ = ["CHROMIUM", "chromium_flags", "find_chromium", "open_headless"]

CHROMIUM = ("chromium", "chromium-browser")


def chromium_flags(user_data_dir) -> list[str]:
    """The headless flags, with a fresh profile in ``user_data_dir``."""
    return ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
            "--disable-component-update", "--disable-sync", "--no-first-run",
            "--disable-dev-shm-usage", f"--user-data-dir={user_data_dir}"]


def find_chromium() -> str | None:
    """The Chromium binary on PATH (Debian's ``chromium``), or None."""
    for name in CHROMIUM:
        if (path := shutil.which(name)) is not None:
            return path
    return None


def open_headless(url: str, user_data_dir, chromium: str | None = None) -> subprocess.Popen:
    """Headless Chromium showing ``url``; end it with ``terminate()``. (Headless Chromium
    takes one URL: a page in more tabs is more processes, each with its own profile.)"""
    binary = chromium or find_chromium()
    if binary is None:
        raise FileNotFoundError("no chromium on PATH: apt-get install chromium")
    return subprocess.Popen([binary, *chromium_flags(user_data_dir),
                             "--remote-debugging-port=0", url],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
