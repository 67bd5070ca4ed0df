"""What the studies, the results and the CLI share: the CSV reader/writer, the plotting
helper, the default FMU paths and the errors' base class."""
import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from cartpole.cosim import describe, paths
from cartpole.errors import CartpoleError, FmuFileError, FmuNotFoundError, UsageError
from cartpole.results import csvio
from cartpole.results.plotting import figure

FIELDS = ("run", "name", "value")


@given(st.lists(st.floats(allow_nan=False), max_size=20))
def test_floats_read_back_to_the_same_bits(tmp_path_factory, values):
    path = tmp_path_factory.mktemp("csv") / "t.csv"
    csvio.write_rows(path, FIELDS, [{"run": i, "name": "a,b", "value": v}
                                    for i, v in enumerate(values)])
    rows = csvio.read_rows(path, {"run": int, "value": float})
    assert [r["value"] for r in rows] == values
    assert all(r["name"] == "a,b" and r["run"] == i for i, r in enumerate(rows))
    assert csvio.read_columns(path, ["value"]) == {"value": values}


def test_a_torn_line_and_comment_rows_are_not_read(tmp_path):
    path = tmp_path / "t.csv"
    with csvio.appender(path, FIELDS) as add:
        add({"run": 0, "name": "x", "value": 0.5})
        add({"run": 1, "name": "y", "value": math.inf})
    with open(path, "a") as f:
        f.write("#,a note,\n2,z")                       # a note, then a crash mid-write
    assert path.read_text().splitlines()[0] == "run,name,value"
    rows = csvio.read_rows(path, {"run": int, "value": float})
    assert rows == [{"run": 0, "name": "x", "value": 0.5},
                    {"run": 1, "name": "y", "value": math.inf}]
    cols = csvio.read_columns(path, ["name", "run"], types={"name": str})
    assert cols == {"name": ["x", "y"], "run": [0.0, 1.0]}
    with pytest.raises(ValueError, match="column 'nope' is not in its header"):
        csvio.read_columns(path, ["nope"])
    with csvio.appender(path, FIELDS) as add:           # appending: no second header
        add({"run": 3, "name": "w", "value": 1.0})
    assert path.read_text().count("run,name,value") == 1


def test_an_atomic_write_that_fails_leaves_the_earlier_file(tmp_path):
    path = tmp_path / "t.csv"
    csvio.write_rows(path, FIELDS, [(0, "old", 1.0)])
    before = path.read_bytes()

    def rows():
        yield (1, "new", 2.0)
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError, match="disk full"):
        csvio.write_rows(path, FIELDS, rows(), atomic=True)
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["t.csv"]


def test_a_figure_is_saved_and_closed_or_only_closed_on_an_error(tmp_path):
    import matplotlib.pyplot as plt

    open_before = len(plt.get_fignums())
    with figure(tmp_path / "a.png", 50, 1, 2, figsize=(4, 2)) as (fig, axes):
        axes[0].plot([0, 1], [1, 0])
    assert (tmp_path / "a.png").read_bytes()[:4] == b"\x89PNG"
    with pytest.raises(ZeroDivisionError):
        with figure(tmp_path / "b.png", 50) as (fig, ax):
            1 / 0
    assert not (tmp_path / "b.png").exists()
    assert len(plt.get_fignums()) == open_before


def test_default_fmu_paths_are_under_dist_of_the_working_directory(tmp_path):
    assert paths.default("controller") == paths.DIST / "CartPoleController.fmu"
    assert str(paths.default("plant")) == paths.PLANT_FMU == "dist/CartPolePlant.fmu"
    assert paths.default("ssp", tmp_path) == tmp_path / "dist" / "CartPole.ssp"
    assert paths.resolve(None, "ssp") == paths.default("ssp")
    assert paths.resolve(tmp_path / "x.fmu", "plant") == tmp_path / "x.fmu"
    assert paths.beside(tmp_path / "a" / "C.fmu", "ssp") == tmp_path / "a" / "CartPole.ssp"
    with pytest.raises(ValueError, match="kind 'model' is not allowed: choose from "
                                         "controller, plant, ssp"):
        paths.default("model")


def test_the_fmu_check_says_what_is_wrong(fmus, tmp_path):
    assert describe.check_fmu(fmus[0], "controller") == fmus[0]
    with pytest.raises(FmuNotFoundError, match=r"plant FMU '.*nope.fmu' not found: build it"):
        describe.check_fmu(tmp_path / "nope.fmu", "plant")
    with pytest.raises(FmuFileError, match="is not a plant FMU"):
        describe.check_fmu(fmus[0], "plant")


def test_errors_share_one_base_and_keep_the_bases_callers_catch():
    from cartpole.cosim.master import CoSimulationError

    assert issubclass(UsageError, CartpoleError) and issubclass(UsageError, ValueError)
    assert issubclass(FmuFileError, CartpoleError) and issubclass(FmuFileError, ValueError)
    assert issubclass(FmuNotFoundError, FmuFileError)
    assert issubclass(FmuNotFoundError, FileNotFoundError)
    assert issubclass(CoSimulationError, CartpoleError)
    assert issubclass(CoSimulationError, RuntimeError)
