"""mkdocs hooks (``mkdocs.yml``): the site's generated pages and blocks, made from the code at
every build, so that no reference is typed twice and none is committed stale.

- :data:`PAGES`: whole pages, ``{path under docs/: function returning its Markdown}``;
- :data:`BLOCKS`: parts of committed pages: a line ``<!-- generated: NAME -->`` in a page
  under ``docs/`` is replaced by ``BLOCKS[NAME]()`` (an unknown name fails the build).

The FMU reference reads the built FMUs: ``dist/`` of the checkout (``python build.py``), or
the folder in ``CARTPOLE_DOCS_FMUS`` (the tests build the site on their own build).
"""
from __future__ import annotations

import contextlib
import os
from pathlib import Path

ROOT = Path(__file__).resolve().parent

__all__ = ["PAGES", "BLOCKS", "fmu_folder", "cli_reference", "fmu_variables", "on_files",
           "on_page_markdown"]

HELP_COLUMNS = "100"                       # argparse wraps help to the terminal: fix it


def fmu_folder() -> Path:
    """Where the built FMUs are read from (``CARTPOLE_DOCS_FMUS``, else ``dist/``)."""
    from cartpole.cosim import paths

    folder = Path(os.environ.get("CARTPOLE_DOCS_FMUS") or ROOT / paths.DIST)
    missing = [n for n in paths.FILES.values() if not (folder / n).is_file()]
    if missing:
        raise RuntimeError(f"the docs' FMU reference needs the built FMUs: {', '.join(missing)} "
                           f"not in {folder} (run `python build.py`, or set CARTPOLE_DOCS_FMUS)")
    return folder


@contextlib.contextmanager
def _columns(width: str):
    old = os.environ.get("COLUMNS")
    os.environ["COLUMNS"] = width
    try:
        yield
    finally:
        if old is None:
            del os.environ["COLUMNS"]
        else:
            os.environ["COLUMNS"] = old


def cli_reference() -> str:
    """Every subcommand's ``--help``, from the parsers ``cartpole`` runs."""
    import argparse

    from cartpole import cli

    with _columns(HELP_COLUMNS):
        parser = cli.build_parser()
        sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
        parts = ["# Command line\n",
                 "Generated from the parsers of the `cartpole` command at every build of this "
                 "site: what `cartpole COMMAND --help` prints. The same flag means the same "
                 "thing in every subcommand (`--controller-fmu`, `--plant-fmu`, `--method`, "
                 "`--stop-time`, `--out`).\n",
                 "```text", parser.format_help().rstrip(), "```\n"]
        for name, p in sub.choices.items():
            parts += [f"## `cartpole {name}`\n", "```text", p.format_help().rstrip(), "```\n"]
    return "\n".join(parts)


def fmu_variables() -> str:
    """Both FMUs' variables, read from the built modelDescriptions."""
    from cartpole.cosim import paths
    from cartpole.cosim.describe import variable_table

    folder = fmu_folder()
    parts = ["# FMU variables\n",
             "Read from the modelDescriptions of the built FMUs at every build of this site "
             "(`cartpole describe FMU` prints the same tables). The FMUs' own "
             "`documentation/index.html` adds value references and variabilities. `min` and "
             "`max` are inclusive; empty: open.\n"]
    for kind in ("controller", "plant"):
        name = paths.FILES[kind]
        parts += [f"## `{name}`\n", variable_table(folder / name), ""]
    return "\n".join(parts)


def _fmu_src(name: str):
    """``fmu_src/NAME.py``, loaded by its path as build.py loads it (it is bundled into the
    FMUs, not a package of the project)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location(f"_cartpole_{name}",
                                                  ROOT / "fmu_src" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _metadata():
    return _fmu_src("fmu_metadata")


def _paragraph(sentences) -> str:
    return " ".join(s if s.endswith((".", ":", ";")) else s + ";" for s in sentences)


def changelog() -> str:
    return (ROOT / "CHANGELOG.md").read_text()


def csv_columns() -> str:
    import cartpole
    from cartpole.results import columns

    return columns.document(cartpole.tables().values())


def exit_statuses() -> str:
    from cartpole.errors import exit_status_table

    return exit_status_table()


# The generated pages, by their path under docs/ (add one here and to mkdocs.yml's nav).
PAGES = {
    "reference/cli.md": cli_reference,
    "reference/fmu-variables.md": fmu_variables,
    "changelog.md": changelog,
}

# The generated blocks of committed pages (``<!-- generated: NAME -->`` on a line of its own).
BLOCKS = {
    "csv-columns": csv_columns,
    "exit-statuses": exit_statuses,
    "fmi-states": lambda: _fmu_src("fmi_states").state_table_markdown(),
    "fmi3-states": lambda: (lambda m: m.state_table_markdown(m.FMI3_COSIMULATION))(
        _fmu_src("fmi_states")),
    "fmu-parameter-rule": lambda: "\n".join(f"- {s}" for s in _metadata().PARAMETER_RULE),
    "fmu-refusals": lambda: _metadata().refusals_markdown(),
    "fmu-step-io": lambda: _metadata().STEP_IO_NOTE,
    "fmu-win64": lambda: "\n".join([_metadata().WIN64_NOTE[0], "",
                                    *(f"- {s}" for s in _metadata().WIN64_NOTE[1:])]),
    "fmu-licences": lambda: "\n".join(
        ["| what | where in the FMU | licence | text in the FMU |", "|---|---|---|---|"]
        + [f"| {what.replace('PYTHONFMU_VERSION', '')} | `{where}` | {spdx} | "
           f"`documentation/licenses/{text}` |"
           for what, where, spdx, text in _metadata().BUNDLED]),
}


def expand(markdown: str, where: str = "") -> str:
    """``markdown`` with each ``<!-- generated: NAME -->`` line replaced by its block."""
    import re

    def block(match):
        name = match.group(1)
        if name not in BLOCKS:
            raise KeyError(f"{where}: generated block {name!r} is unknown: the blocks are "
                           f"{', '.join(sorted(BLOCKS))} (docs_hooks.BLOCKS)")
        return BLOCKS[name]().rstrip("\n")

    return re.sub(r"^<!-- generated: ([\w-]+) -->$", block, markdown, flags=re.M)


def on_files(files, config):
    """mkdocs: add each page of :data:`PAGES`, generated now."""
    from mkdocs.structure.files import File

    for uri, make in PAGES.items():
        if files.get_file_from_path(uri) is not None:
            raise RuntimeError(f"docs/{uri} is generated (docs_hooks.PAGES): remove the "
                               "committed file")
        files.append(File.generated(config, uri, content=make()))
    return files


def on_page_markdown(markdown, page, config, files):
    """mkdocs: fill a page's generated blocks."""
    return expand(markdown, page.file.src_uri)
