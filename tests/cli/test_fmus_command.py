"""``cartpole fmus --out DIR``: the default FMUs and SSP, written where a tool wants them."""
from pathlib import Path

import pytest

from cartpole import cli
from cartpole.cosim import paths

FMI2 = list(paths.FILES.values())          # the controller, the plants and the SSP
FMI3 = list(paths.FMI3_FILES.values())     # the same in FMI 3.0 (two of them under fmi3/)
NAMES = sorted(FMI2 + FMI3)


def written(out: Path) -> list[str]:
    return sorted(str(p.relative_to(out)) for p in out.rglob("*") if p.is_file())


@pytest.fixture
def installed_here(fmus, monkeypatch):
    """The session's build as if installed with cartpole (the folder holds the SSP too)."""
    monkeypatch.setattr(paths, "INSTALLED", Path(fmus[0]).parent)
    assert paths.installed()
    return Path(fmus[0]).parent


def test_writes_the_installed_files_byte_for_byte(installed_here, tmp_path, capsys):
    out = tmp_path / "a" / "b"
    (tmp_path / "a").mkdir()
    assert cli.main(["fmus", "--out", str(out)]) == 0
    assert written(out) == NAMES
    for name in NAMES:
        assert (out / name).read_bytes() == (installed_here / name).read_bytes()
    assert capsys.readouterr().out.split() == [str(out / n) for n in FMI2 + FMI3]
    assert paths.default("controller") == installed_here / "CartPoleController.fmu"
    assert "installed with cartpole" in paths.default_help("plant")


def test_without_fmus_it_says_where_it_looked_and_writes_nothing(monkeypatch, tmp_path, capsys):
    monkeypatch.setattr(paths, "INSTALLED", tmp_path / "nothing")
    monkeypatch.chdir(tmp_path)
    assert not paths.installed() and paths.default("plant") == Path("dist/CartPolePlant.fmu")
    assert cli.main(["fmus", "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert "cartpole fmus: error: no FMUs to write: dist/CartPoleController.fmu" in err
    assert "python build.py" in err
    assert not (tmp_path / "out").exists()


def test_out_must_be_a_folder(installed_here, tmp_path, capsys):
    (tmp_path / "f").write_text("")
    assert cli.main(["fmus", "--out", str(tmp_path / "f")]) == 2
    assert "--out" in capsys.readouterr().err and (tmp_path / "f").read_text() == ""


@pytest.mark.parametrize("version, names", [("2", FMI2), ("3", FMI3)])
def test_one_standards_files_only(installed_here, tmp_path, capsys, version, names):
    out = tmp_path / "out"
    assert cli.main(["fmus", "--out", str(out), "--fmi-version", version]) == 0
    assert written(out) == sorted(names)
    from fmpy import read_model_description
    for name in names:
        if name.endswith(".fmu"):
            assert read_model_description(str(out / name)).fmiVersion == f"{version}.0"
