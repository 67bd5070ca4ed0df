import pytest


@pytest.fixture(scope="session")
def libcomedi(tmp_path_factory):
    """The simulated libcomedi (tests/hil/comedi_sim/comedi_sim.c), built once per session
    into a private folder."""
    from comedi_card import build

    return build(tmp_path_factory.mktemp("comedi_sim"))
