import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


@pytest.fixture(scope="session")
def fmus(tmp_path_factory):
    """Both FMUs, built once per test session into a private folder."""
    import build

    out = build.build(tmp_path_factory.mktemp("dist"))
    return out["CartPoleController"], out["CartPolePlant"]
