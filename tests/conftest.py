"""Shared fixtures: the shared-data folder and small synthetic animations."""

import pytest

from hsis_nlp.data import data_dir


@pytest.fixture(scope="session")
def shared_data():
    """The folder of the shared animations; skips the test where it is absent."""
    d = data_dir()
    if not (d / "README.md").exists():
        pytest.skip(
            f"shared animations not found at {d} (set HSIS_DATA to the folder "
            "holding cat-poses.obj, cube/ ... to run this test)"
        )
    return d
