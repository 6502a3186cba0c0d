"""Shared fixtures: the shared-data folder and small synthetic animations."""

import os

import pytest

from hsis_nlp.data import data_dir


@pytest.fixture(scope="session", autouse=True)
def _own_cache(tmp_path_factory):
    """The suite's caches (compiled objectives, recipes) in a folder of its own, not the
    user's ~/.cache (a test that stops an hsis process hard would leave its build there)."""
    if "HSIS_CACHE" not in os.environ:
        os.environ["HSIS_CACHE"] = str(tmp_path_factory.mktemp("hsis-cache"))
    yield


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
