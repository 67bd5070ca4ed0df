"""Build the controller FMU and the plant FMU into dist/.

    python build.py [--dest DIR]

Each FMU bundles the project packages it needs under a private package name
``<slave module>_lib``, where the slave module's name carries a hash of
everything bundled: two different builds (or the host's own copy of the
project) loaded in one process never share modules. The output is
byte-for-byte reproducible: rebuilding unchanged sources rewrites the same files.
"""
from __future__ import annotations

import argparse
import hashlib
import shutil
import sys
import tempfile
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent

# FMU name -> (slave source, project packages bundled next to fmu_support).
FMUS = {
    "CartPoleController": ("fmu_src/cartpole_controller.py", ("controller", "plant")),
    "CartPolePlant": ("fmu_src/cartpole_plant.py", ("plant",)),
}
SUPPORT = "fmu_src/fmu_support.py"


def _sources(slave: str, packages) -> list[Path]:
    files = [ROOT / slave, ROOT / SUPPORT]
    for pkg in packages:
        files += sorted((ROOT / pkg).rglob("*.py"))
    return files


def _digest(files) -> str:
    h = hashlib.sha256()
    for f in files:
        h.update(str(f.relative_to(ROOT)).encode() + b"\0" + f.read_bytes() + b"\0")
    return h.hexdigest()


def _reproducible_zip(path: Path) -> None:
    """Rewrite a zip with sorted entries and fixed timestamps."""
    with zipfile.ZipFile(path) as z:
        entries = sorted((i.filename, z.read(i)) for i in z.infolist() if not i.is_dir())
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as z:
        for name, data in entries:
            info = zipfile.ZipInfo(name, date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = 0o644 << 16
            z.writestr(info, data)


def build_fmu(name: str, dest: Path) -> Path:
    """Build one FMU into ``dest`` and return its path."""
    from pythonfmu import FmuBuilder

    slave, packages = FMUS[name]
    digest = _digest(_sources(slave, packages))
    module = f"{Path(slave).stem}_{digest[:12]}"
    with tempfile.TemporaryDirectory(prefix="cartpole_build_") as tmp:
        stage = Path(tmp)
        script = stage / f"{module}.py"
        shutil.copy2(ROOT / slave, script)
        lib = stage / f"{module}_lib"
        lib.mkdir()
        guid = "{%s-%s-%s-%s-%s}" % (digest[:8], digest[8:12], digest[12:16], digest[16:20],
                                     digest[20:32])
        (lib / "__init__.py").write_text(f'"""Bundled project code of {name}."""\n'
                                         f'GUID = "{guid}"\n')
        shutil.copy2(ROOT / SUPPORT, lib / "fmu_support.py")
        for pkg in packages:
            shutil.copytree(ROOT / pkg, lib / pkg,
                            ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
        dest.mkdir(parents=True, exist_ok=True)
        out = dest / f"{name}.fmu"
        staged = stage / "out" / f"{name}.fmu"
        try:
            FmuBuilder.build_FMU(script, dest=staged, project_files=[lib],
                                 canGetAndSetFMUstate=True, canSerializeFMUstate=True)
        finally:
            for mod in [m for m in sys.modules if m == module or m.startswith(module + "_lib")]:
                del sys.modules[mod]
            if str(stage) in sys.path:
                sys.path.remove(str(stage))
        _reproducible_zip(staged)
        unchanged = out.exists() and out.read_bytes() == staged.read_bytes()
        if not unchanged:
            shutil.copyfile(staged, out)
    print(f"{'unchanged' if unchanged else 'built'}: {out.relative_to(ROOT) if out.is_relative_to(ROOT) else out}"
          f" (guid {guid}, {out.stat().st_size} bytes)")
    return out


def build(dest: Path = ROOT / "dist") -> dict[str, Path]:
    """Build every FMU into ``dest``; returns name -> path."""
    return {name: build_fmu(name, Path(dest)) for name in FMUS}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dest", default=str(ROOT / "dist"), help="output folder (default dist/)")
    args = parser.parse_args(argv)
    build(Path(args.dest))
    return 0


if __name__ == "__main__":
    sys.exit(main())
