"""Every training test runs torch on one intra-op thread (``tests.support.training.one_thread``,
applied once per module): two threads on two shared cores spin while the other is descheduled.

The whole-run tests of vt-train share a tiny dataset and preset (one of each per module)."""

from pathlib import Path

import pytest

from tests.support.train_cli import write_tiny_preset
from tests.support.training import one_thread, write_dataset

__all__ = ["one_thread", "tiny_dataset", "tiny_preset"]


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """4 trials of 4 pairs at 24 px: two grouped folds of two trials, a run of seconds."""
    return write_dataset(
        tmp_path_factory.mktemp("tiny-ds") / "ds", n_trials=4, pairs_per_trial=4, image_size=24
    )


@pytest.fixture(scope="module")
def tiny_preset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """:data:`tests.support.train_cli.TINY_PRESET` as a preset file."""
    return write_tiny_preset(tmp_path_factory.mktemp("tiny-preset") / "tiny.toml")
