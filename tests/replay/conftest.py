"""The recorded fill most replay tests replay (one per module that asks for it)."""

from pathlib import Path

import pytest

from tests.support.replay import record_sim_fill


@pytest.fixture(scope="module")
def fill_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An open-loop fill to 40 ml on the simulated rig, recorded by vt-record's batch API, with
    its camera (so it can be labeled and replayed with an image model)."""
    return record_sim_fill(tmp_path_factory.mktemp("fill") / "raw")
