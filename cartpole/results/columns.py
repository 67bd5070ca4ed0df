"""The columns and units of the CSV files the project writes: how a table is described.

The CSV headers carry bare column names, so that ``numpy.genfromtxt(names=True)``,
``csv.DictReader``, pandas and :func:`cartpole.results.records.read_csv` read them as they
are; the units travel beside them:

- in ``docs/data.md``, rendered by :func:`document` from :func:`cartpole.tables` (a test
  keeps the two equal);
- in a W3C CSV-on-the-Web metadata file beside the files (:func:`write_metadata`,
  :func:`write_file_metadata`), which CSVW tools find by themselves: each column's
  ``name``, ``dc:description`` and, where it has one, its unit as ``schema:unitText``.

Each writer owns its table, beside its column list, and imports only :class:`Column` and
:class:`Table` from here: :data:`RUN` (``results.FIELDS`` with ``results.UNITS``, both and
the signals' meanings from :mod:`plant.interface`) here, the HIL log in
:mod:`cartpole.hil.loop`, the studies' in their modules. :func:`cartpole.tables` gathers
them; a test checks that every table has exactly its writer's columns.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from cartpole.results.records import FIELDS, UNITS
from cartpole.results.outputs import write_text
from plant import interface

__all__ = ["Column", "Table", "RUN", "unit", "meaning", "markdown", "document", "csvw_table",
           "write_metadata", "write_file_metadata"]


@dataclass(frozen=True)
class Column:
    """One CSV column: its header name, unit ("" for text, flags, booleans) and meaning."""

    name: str
    unit: str
    description: str


@dataclass(frozen=True)
class Table:
    """One kind of CSV file: who writes it, where, and its columns in file order."""

    key: str
    title: str
    written_by: str
    columns: tuple
    notes: str = ""


# A run's columns are the FMUs' output signals (their meanings: plant.interface) and t;
# what a run adds to a signal's meaning, and the columns that say more than the signal.
_RUN_NOTES = {"theta": " (x1)", "omega": " (x2)", "x": " (x3)", "v": " (x4)",
              "beta_hat": "; 0 otherwise", "w": "; 0 otherwise"}
_RUN_OWN = {
    "t": "time of the row; row k holds the plant at t_k and the controller's sample at t_k",
    "u": "force on the cart, held over [t_k, t_k+1); the last row repeats the last force",
}


def unit(name: str) -> str:
    """A plant signal's unit, as the interface declares it."""
    return interface.variable(interface.PLANT, name).unit


def meaning(name: str) -> str:
    """A plant signal's meaning, as the interface declares it."""
    return interface.variable(interface.PLANT, name).description


def _run_description(name: str) -> str:
    if name in _RUN_OWN:
        return _RUN_OWN[name]
    fmu = interface.PLANT if name in interface.names(interface.PLANT, "output") else \
        interface.CONTROLLER
    return interface.variable(fmu, name).description + _RUN_NOTES.get(name, "")


RUN = Table("run", "One closed-loop run",
            "`cartpole simulate --out FILE`; `cartpole reproduce`: `results/runs/SCENARIO_METHOD"
            ".csv` and `results/runs/SCENARIO_METHOD_TSms.csv`",
            tuple(Column(n, u, _run_description(n)) for n, u in zip(FIELDS, UNITS)))


def markdown(table: Table) -> str:
    """The table's section of ``docs/data.md``."""
    lines = [f"### {table.title} (`{table.key}`)", "", f"Written by {table.written_by}.", "",
             "| column | unit | meaning |", "|---|---|---|"]
    lines += [f"| `{c.name}` | {c.unit or '-'} | {c.description} |" for c in table.columns]
    if table.notes:
        lines += ["", table.notes]
    return "\n".join(lines) + "\n"


def document(tables) -> str:
    """The sections of ``tables`` (an iterable of :class:`Table`, e.g.
    ``cartpole.tables().values()``), in their order: the body of ``docs/data.md``."""
    return "\n".join(markdown(t) for t in tables)


def csvw_table(url: str, table: Table) -> dict:
    """A CSVW table description of the file ``url`` (relative to the metadata file)."""
    columns = []
    for c in table.columns:
        col = {"name": c.name, "titles": c.name, "dc:description": c.description}
        if c.unit:
            col["schema:unitText"] = c.unit
        columns.append(col)
    out = {"url": url, "dc:title": table.title, "tableSchema": {"columns": columns}}
    if table.notes:
        out["notes"] = [table.notes]
    return out


def write_file_metadata(path, table: Table, notes: dict | None = None) -> Path:
    """Write ``PATH-metadata.json`` (CSVW's metadata of one file) for the CSV ``path`` of
    ``table``.

    ``notes``: what else the file's reader should know, e.g. the parameters that ran.
    """
    path = Path(path)
    table = csvw_table(path.name, table)
    if notes:
        table.setdefault("notes", []).append(notes)
    doc = {"@context": "http://www.w3.org/ns/csvw", **table}
    out = metadata_path(path)
    write_text(out, json.dumps(doc, indent=1) + "\n")
    return out


def metadata_path(path) -> Path:
    """Where :func:`write_file_metadata` writes the metadata of the CSV ``path``."""
    path = Path(path)
    return path.with_name(path.name + "-metadata.json")


def write_metadata(folder, files: dict) -> Path:
    """Write ``folder/csv-metadata.json`` describing ``files`` (``{file name: Table}``)."""
    folder = Path(folder)
    doc = {"@context": "http://www.w3.org/ns/csvw",
           "dc:description": "Columns and units of the CSV files in this folder; see "
                             "docs/data.md of cartpole-smc.",
           "tables": [csvw_table(name, table) for name, table in sorted(files.items())]}
    path = folder / "csv-metadata.json"
    write_text(path, json.dumps(doc, indent=1) + "\n")
    return path
