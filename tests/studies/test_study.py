"""The report and the docs' results page say what a fresh ``cartpole reproduce`` says."""
import csv
import fcntl
import json
import math
import re
from pathlib import Path

import numpy as np
import pytest

from cartpole import tables
from cartpole.studies.reproduce import METHODS, STUDY_TS, reproduce
from cartpole.results.records import FIELDS, read_csv

ROOT = Path(__file__).resolve().parents[2]
README = (ROOT / "README.md").read_text()
PAGE = (ROOT / "docs" / "results" / "paper_study.md").read_text()   # written by reproduce
INDEX_KEYS = ("iae_x1", "iae_x3", "itae_x1", "itae_x3")


@pytest.fixture(scope="session")
def study(fmus, tmp_path_factory, worker_id):
    """The full study (10 s), run once per test session, shared by the xdist workers."""
    base = tmp_path_factory.getbasetemp()
    root = base if worker_id == "master" else base.parent   # the session's, not older ones
    out = root / "study"
    with open(root / "study.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not (out / "report.md").exists():
            reproduce(out, stop_time=10.0, controller_fmu=fmus[0], plant_fmu=fmus[1],
                      progress=False)
    return out


def _rows(out):
    with open(out / "indices.csv", newline="") as f:
        return list(csv.DictReader(f))


def _row(rows, sc, m, ts=STUDY_TS):
    found = [r for r in rows if r["scenario"] == sc and r["method"] == m
             and math.isclose(float(r["Ts"]), ts)]
    assert len(found) == 1, (sc, m, ts)
    return {k: (float(v) if k not in ("scenario", "method") else v) for k, v in found[0].items()}


def _table(text, header_start):
    """The body rows of the Markdown table whose header line starts with ``header_start``."""
    lines = text[text.index(header_start):].splitlines()
    body = []
    for line in lines[2:]:
        if not line.startswith("|"):
            break
        body.append([c.strip() for c in line.strip("|").split("|")])
    return body


def test_table2_cells_are_the_1ms_rows_of_indices_csv(study):
    rows = _rows(study)
    report = (study / "report.md").read_text()
    body = _table(report, "| method | IAE x1 ours")
    assert [b[0] for b in body] == [m.upper() for m in METHODS]
    for cells in body:
        r = _row(rows, "nominal", cells[0].lower())
        ours = cells[1::3]
        assert ours == [f"{r[k]:.4f}" for k in INDEX_KEYS], cells
    # The 10 ms row of the chattering study differs: a table keyed without Ts would show it.
    slow = _row(rows, "nominal", "astdtsmc", 0.01)
    astd = [c for c in body if c[0] == "ASTDTSMC"][0]
    assert astd[1] != f"{slow['iae_x1']:.4f}"
    all_rows = _table(report, "| scenario | method | iae_x1")
    for cells in all_rows:
        r = _row(rows, cells[0], cells[1])
        assert cells[2:9] == [f"{r[k]:.4g}" for k in
                              ("iae_x1", "iae_x3", "itae_x1", "itae_x3", "beta_hat_end",
                               "u_total_variation", "x3_peak")], cells


def _summary_blocks(report):
    part = report.split("## Summary\n", 1)[1].split("\n## ", 1)[0]
    part = part.split("that of the default run.)\n\n", 1)[1]
    study, chat = part.split("\nPast t = ", 1)
    return study.strip("\n") + "\n", ("Past t = " + chat).strip("\n") + "\n"


def test_the_results_page_is_the_fresh_runs(study):
    report = (study / "report.md").read_text()
    for block in _summary_blocks(report):
        assert block in PAGE, f"docs/results/paper_study.md is stale: copy the run's:\n{block}"
    page = (study / "paper_study.md").read_text()
    assert page.startswith("<!-- written by: cartpole reproduce --stop-time 10, on ")
    assert page.split("\n", 1)[1] == PAGE.split("\n", 1)[1], "copy paper_study.md of a fresh run"


def test_the_results_page_tables_match_indices_csv(study):
    """Each cell of the results page's two study tables, against the row it names."""
    import cartpole.studies.paper as paper

    rows = _rows(study)
    body = _table(PAGE, "| nominal | IAE x1")
    assert [b[0] for b in body] == [m.upper() for m in METHODS]
    for cells in body:
        m = cells[0].lower()
        r = _row(rows, "nominal", m)
        assert cells[1:5] == [f"{r[k]:.4g} ({paper.TABLE2[m][k]:.4g})" for k in INDEX_KEYS]
        beta = (f"{r['beta_hat_end']:.4g} ({paper.BETA_HAT_END[m]})"
                if m in paper.BETA_HAT_END else "-")
        assert cells[5:] == [beta, f"{r['u_total_variation']:.4g}", f"{r['x3_peak']:.3g}"]
    body = _table(PAGE, "| Ts | TV of u, explicit")
    assert [b[0] for b in body] == ["1 ms", "5 ms", "10 ms"]
    for cells, ts in zip(body, (1e-3, 5e-3, 1e-2)):
        e, i = _row(rows, "nominal", "astdtsmc", ts), _row(rows, "nominal", "astdtsmc-implicit", ts)
        assert cells[1:] == [f"{e['u_tv_per_s']:.3g}", f"{i['u_tv_per_s']:.3g}",
                             f"{e['u_rms_above_50hz']:.3g}", f"{i['u_rms_above_50hz']:.2g}",
                             f"{e['iae_x1']:.2f}", f"{i['iae_x1']:.2f}"]


def test_the_results_page_quotes_the_numbers_the_rows_give(study):
    """Numbers in the page's prose that name a row: the TV ratio and the reversals."""
    rows = _rows(study)
    a, d = _row(rows, "nominal", "astdtsmc"), _row(rows, "nominal", "dsmc")
    assert (f"its total variation over the run is "
            f"{a['u_total_variation'] / d['u_total_variation']:.0f} times DSMC's") in PAGE
    assert f"change direction at {a['u_reversals']:.0%} of the samples" in PAGE
    rig_e, rig_i = _row(rows, "rig-catch", "astdtsmc"), _row(rows, "rig-catch", "astdtsmc-implicit")
    assert f"TV {rig_i['u_tv_per_s']:.4g} against {rig_e['u_tv_per_s']:.4g} N/s" in PAGE


def test_csv_files_read_with_common_readers_and_carry_units(study):
    import pandas
    known = tables()
    for folder in (study, study / "runs"):
        meta = json.loads((folder / "csv-metadata.json").read_text())
        described = {t["url"]: t for t in meta["tables"]}
        assert set(described) == {p.name for p in folder.glob("*.csv")}
        for name, t in described.items():
            path = folder / name
            header = path.read_text().splitlines()[0].split(",")
            columns = [c["name"] for c in t["tableSchema"]["columns"]]
            assert columns == header, name
            kind = {k.title: k for k in known.values()}[t["dc:title"]]
            assert [c.get("schema:unitText", "") for c in t["tableSchema"]["columns"]] == \
                [c.unit for c in kind.columns]
            if kind.key == "hil_log":
                frame = pandas.read_csv(path, comment="#")
                data = np.genfromtxt(path, delimiter=",", names=True, dtype=None,
                                     encoding="utf-8")
            else:
                frame = pandas.read_csv(path)
                data = np.genfromtxt(path, delimiter=",", names=True, dtype=None,
                                     encoding="utf-8")
            assert list(frame.columns) == header
            assert list(data.dtype.names) == header
            with open(path, newline="") as f:
                assert csv.DictReader(f).fieldnames == header
    run = study / "runs" / "nominal_astdtsmc.csv"
    assert read_csv(run).dtype.names == FIELDS
    assert tables()["run"].columns[5].unit == "N"


def test_docs_and_report_reference_only_files_in_the_repo(study):
    """Every link and every path in backticks names a file that exists: a docs page's links
    relative to the page (the site's generated pages count, by docs_hooks.PAGES)."""
    import docs_hooks

    report = (study / "report.md").read_text()
    docs = [(p.relative_to(ROOT), p.read_text()) for p in sorted((ROOT / "docs").rglob("*.md"))]
    generated = {ROOT / "docs" / uri for uri in docs_hooks.PAGES}
    for name, text in ((Path("README.md"), README), (Path("report.md"), report), *docs):
        links = re.findall(r"\]\(([^)#\s]+)\)", text)
        spans = re.findall(r"`((?:docs|shared|cartpole|tests|studies|examples)/[^`\s]*)`", text)
        for ref in links + spans:
            if ref.startswith(("http://", "https://")) or any(c in ref for c in "<*") or \
                    str(name) == "report.md" and \
                    (study / ref).exists():
                continue
            assert not ref.startswith("shared/"), f"{name} sends the reader to {ref}"
            base = ROOT / name.parent if ref in links and name.parts[0] == "docs" else ROOT
            target = (base / ref).resolve()
            assert target.exists() or target in generated, \
                f"{name} references {ref}, not in the repository"
        assert "READING.md" not in text and "shared/" not in text, name
