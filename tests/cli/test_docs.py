"""The README, the docs site and the examples stay true: the site builds strict, every
```bash and ```python block runs as printed, the README stays a short guide."""
import os
import re
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from cartpole.cosim.describe import variable_table

ROOT = Path(__file__).resolve().parents[2]
# What renders docs/data.md's tables (docs/data.md names it).
DATA_COMMAND = ("python -c 'import cartpole; from cartpole.results.columns import document; "
                "print(document(cartpole.tables().values()), end=\"\")'")
README = (ROOT / "README.md").read_text()
DOCS = ROOT / "docs"
README_MAX_LINES = 250
# A block that runs: ```bash or ```python at any indentation, up to its closing fence.
BLOCK = re.compile(r"^( *)```(bash|python)\n(.*?)^\1```$", re.S | re.M)
BLOCK_TIMEOUT_S = 120          # each block must run in < 20 s on a quiet machine


def _pages():
    return [ROOT / "README.md", *sorted(DOCS.rglob("*.md"))]


def _blocks(path):
    text = path.read_text()
    return [(m.group(2), textwrap.dedent(m.group(3)), text.count("\n", 0, m.start()) + 1)
            for m in BLOCK.finditer(text)]


def test_the_site_builds_strict_with_the_generated_reference(fmus, tmp_path, monkeypatch):
    """mkdocs build --strict; the generated pages are the code's: every subcommand's help,
    both FMUs' variable tables (of this session's build), every CSV table, the FMU rules."""
    import docs_hooks

    import cartpole

    site = tmp_path / "site"
    env = {**os.environ, "CARTPOLE_DOCS_FMUS": str(Path(fmus[0]).parent),
           "NO_MKDOCS_2_WARNING": "1"}
    proc = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir",
                           str(site)], cwd=ROOT, env=env, capture_output=True, text=True,
                          timeout=600)
    assert proc.returncode == 0, proc.stderr
    html = {p.relative_to(site).parent.as_posix(): p.read_text() for p in site.rglob("index.html")}
    nav = {line.split(": ", 1)[1].strip() for line in (ROOT / "mkdocs.yml").read_text().splitlines()
           if re.match(r"^ +- [^:]+: [\w/.-]+\.md$", line)}
    committed = {p.relative_to(DOCS).as_posix() for p in DOCS.rglob("*.md")}
    assert committed | set(docs_hooks.PAGES) == nav, "every page is in mkdocs.yml's nav"
    for name in ("simulate", "reproduce", "hil", "fmus", "sweep", "rig-check"):
        assert f"cartpole {name}" in html["reference/cli"]
    monkeypatch.setenv("CARTPOLE_DOCS_FMUS", str(Path(fmus[0]).parent))
    page = docs_hooks.fmu_variables()
    for path in fmus:
        assert variable_table(path) in page
    assert "<code>theta0</code>" in html["reference/fmu-variables"]
    for table in cartpole.tables().values():
        assert table.title in html["data"]
    assert "generated:" not in "".join(html.values())
    assert "fmi2Discard" in html["reference/fmus"] and "MPL-2.0" in html["reference/fmus"]
    assert "cartpole.cosim.master.cosimulate" in html["reference/api"]


def test_a_generated_page_is_never_committed_and_an_unknown_block_fails():
    import docs_hooks

    for uri in docs_hooks.PAGES:
        assert not (DOCS / uri).exists(), f"docs/{uri} is generated at build: remove it"
    with pytest.raises(KeyError, match="generated block 'nothing' is unknown"):
        docs_hooks.expand("a\n<!-- generated: nothing -->\n", "x.md")
    assert "| parameter out of range |" in docs_hooks.expand("<!-- generated: fmu-refusals -->")


@pytest.fixture(scope="session")
def docs_workspace_template(fmus, tmp_path_factory):
    """What a reader's clone has: dist/ with the built FMUs and SSP, examples/, studies/."""
    base = tmp_path_factory.mktemp("docs_template")
    shutil.copytree(Path(fmus[0]).parent, base / "dist")
    for name in ("examples", "studies"):
        shutil.copytree(ROOT / name, base / name)
    return base


@pytest.mark.parametrize("page", [str(p.relative_to(ROOT)) for p in _pages() if _blocks(p)])
def test_every_code_block_runs_as_printed(page, docs_workspace_template, tmp_path):
    """The page's ```bash and ```python blocks, in order, in a folder like a clone's root
    (the commands of the virtual environment first on PATH); ```text blocks are not run."""
    work = tmp_path / "clone"
    shutil.copytree(docs_workspace_template, work, symlinks=True)
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}",
           "MPLBACKEND": "Agg"}
    for kind, code, line in _blocks(ROOT / page):
        if kind == "bash":
            cmd = ["bash", "-euo", "pipefail", "-c", code]
        else:
            script = tmp_path / f"block_{line}.py"
            script.write_text(code)
            cmd = [sys.executable, str(script)]
        proc = subprocess.run(cmd, cwd=work, env=env, capture_output=True, text=True,
                              timeout=BLOCK_TIMEOUT_S)
        assert proc.returncode == 0, f"{page}:{line}: the block fails:\n{code}\n{proc.stderr}"


HISTORY = {"a date": r"\b20\d\d-\d\d-\d\d\b", "an issue number": r"\b[Ii]ssues? \d+|#\d+\b",
           "a before note": r"\([Bb]efore[:,]|\bbefore: ", "a day": r"\b(today|yesterday)\b|"
           r"\bthis (morning|afternoon|evening)\b"}


@pytest.mark.parametrize("page", [str(p.relative_to(ROOT)) for p in _pages()])
def test_docs_carry_no_history(page):
    """Users' docs: no dates, no issue numbers, no "before:" notes (history is CHANGELOG.md's)."""
    text = (ROOT / page).read_text()
    for what, pattern in HISTORY.items():
        found = re.search(pattern, text)
        assert not found, f"{page} has {what}: {text[max(0, found.start() - 60):found.end() + 20]!r}"


def test_readme_is_a_short_guide_without_history():
    lines = README.splitlines()
    assert len(lines) <= README_MAX_LINES, f"README has {len(lines)} lines"
    assert any(re.search(pattern, "see issue 23, fixed 2026-12-12 (before: a crash)")
               for pattern in HISTORY.values())
    for use in ("## Use 1: the FMUs in another tool", "## Use 2: a co-simulation or a study",
                "## Use 3: hardware in the loop", "## Documentation", "## Quick start"):
        assert use in README
    # each use has an example that runs (a ```bash or ```python block in its section)
    for part in README.split("\n## ")[1:]:
        if part.startswith("Use "):
            assert BLOCK.search(part), part.splitlines()[0]


def test_readme_test_command_is_what_ci_runs():
    ci = (ROOT / ".ci" / "run").read_text().strip().splitlines()[-1]
    assert f"   {ci}\n" in README


def test_examples_run(fmus):
    sys.path.insert(0, str(ROOT / "examples"))
    try:
        import fmpy_usage
    finally:
        sys.path.pop(0)
    r = fmpy_usage.plant_alone(fmus[1], show_plot=False)
    assert r["theta"][-1] < -0.5          # falls from -0.1 rad without a force
    result, idx = fmpy_usage.closed_loop(*fmus, show_plot=False)
    assert abs(result["theta"][-1]) < 0.2 and idx["iae_x1"] > 0


def test_cli_help_lists_every_subcommand():
    out = subprocess.run([sys.executable, "-m", "cartpole", "--help"], capture_output=True,
                         text=True, cwd=ROOT, check=True).stdout
    for cmd in ("simulate", "reproduce", "describe", "bench"):
        assert re.search(rf"\b{cmd}\b", out)


def test_data_document_is_the_code_column_lists():
    """docs/data.md's tables are generated from cartpole.tables(), whose tables are the
    writers' lists."""
    from cartpole.results import columns
    from cartpole.studies import reproduce
    from cartpole.results import records as results
    from cartpole.studies import sweep
    from cartpole.hil import master

    import cartpole

    t = cartpole.tables()
    assert [c.name for c in t["run"].columns] == list(results.FIELDS)
    assert [c.unit for c in t["run"].columns] == list(results.UNITS)
    assert [c.name for c in t["indices"].columns] == list(reproduce.COLUMNS)
    assert [c.name for c in t["hil_log"].columns] == list(master.LOG_FIELDS)
    assert [c.name for c in t["sweep"].columns] == list(sweep.RESULT_FIELDS)
    from cartpole.studies import rig_study
    assert [c.name for c in t["rig_study"].columns] == list(rig_study.RESULT_FIELDS)
    from cartpole.studies import limit_cycle
    assert [c.name for c in t["limit_cycle"].columns] == list(limit_cycle.RESULT_FIELDS)
    import controller
    assert [c.name for c in t["force_psd"].columns] == ["freq_hz", *(
        f"psd_{m}{suffix}" for m in controller.METHODS
        for suffix in limit_cycle.PSD_ROWS.values())]
    import docs_hooks

    doc = docs_hooks.expand((ROOT / "docs" / "data.md").read_text())
    assert columns.document(t.values()) in doc


def test_no_tracked_file_sends_the_reader_to_shared():
    files = subprocess.run(["git", "ls-files"], capture_output=True, text=True, cwd=ROOT,
                           check=True).stdout.split()
    for name in files:
        path = ROOT / name
        if path.suffix in (".png", ".fmu", ".ssp") or not path.is_file():
            continue
        text = path.read_text(errors="replace")
        assert not re.search(r"\bshared/(paper|READING)", text), f"{name} points to shared/"


def test_reading_is_in_the_repository_and_cites_the_paper():
    text = (ROOT / "docs" / "reading.md").read_text()
    for ref in ("eq. (29)", "eq. (5)", "eq. (16)", "Table 1", "Table 2"):
        assert ref in text
    for erratum in range(1, 9):
        assert f"| E{erratum} |" in text
    assert "docs/reading.md" in README


def test_the_layout_section_names_what_is_there():
    block = (DOCS / "reference" / "layout.md").read_text().split("```", 2)[1]
    top, inner = [], []                  # names at the left margin; cartpole/'s, indented 2
    for line in block.splitlines():
        indent = len(line) - len(line.lstrip())
        if line.strip() and indent in (0, 2):
            (top if indent == 0 else inner).append(line.split()[0])
    for name in top:
        assert (ROOT / name).exists(), name
    for name in inner:
        assert (ROOT / "cartpole" / name).exists(), name
    # every package of cartpole/ and every layer folder of tests/ is in it
    for pkg in (ROOT / "cartpole").iterdir():
        if (pkg / "__init__.py").exists():
            assert f"{pkg.name}/" in inner, pkg.name
    for folder in (ROOT / "tests").iterdir():
        if folder.is_dir() and any(folder.glob("test_*.py")):
            assert f"{folder.name}/" in block, folder.name


def test_describe_updates_the_tables_of_a_markdown_file_in_place(fmus, tmp_path):
    from cartpole import cli

    page = "\n".join(f"### `{p.name}`\n\n{variable_table(p)}\n" for p in fmus) + "\nend\n"
    copy = tmp_path / "tables.md"
    # Tables of another build in a copy: the command puts each back under its heading.
    copy.write_text(page.replace(variable_table(fmus[0]), "| stale |"))
    assert cli.main(["describe", str(fmus[0]), str(fmus[1]), "--update-readme", str(copy)]) == 0
    assert copy.read_text() == page
    assert cli.main(["describe", str(fmus[0]), "--update-readme", str(tmp_path / "none.md")]) == 2
