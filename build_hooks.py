"""setuptools' ``build_py`` that also builds the FMUs and the SSP into the wheel.

A non-editable install (``pip install .``) then ships them in ``cartpole/fmus/``
(``cartpole.cosim.paths.INSTALLED``): no compiler is needed where they are used,
and ``cartpole fmus --out DIR`` writes them where a tool wants them. An editable
install builds nothing here: a checkout runs ``python build.py`` into ``dist/``.
"""
from __future__ import annotations

import importlib.util
from pathlib import Path

from setuptools.command.build_py import build_py

ROOT = Path(__file__).resolve().parent


class BuildPy(build_py):
    """``build_py``, then build.py's :func:`build` into ``BUILD_LIB/cartpole/fmus``."""

    def run(self):
        super().run()
        if getattr(self, "editable_mode", False):
            return
        spec = importlib.util.spec_from_file_location("cartpole_build", ROOT / "build.py")
        builder = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(builder)
        builder.build(Path(self.build_lib) / "cartpole" / "fmus")
