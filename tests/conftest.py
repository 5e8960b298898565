"""Shared test fixtures: the shipped cell, loaded once per session; numba kernels compiled before any test."""

import pytest

from weldctl.config import load_cell


@pytest.fixture(scope="session", autouse=True)
def compiled_kernels():
    """Compile (or load from numba's cache) the plant's and the monitors' kernels once, in this process, before
    any test: on a fresh clone the plant's take about a minute, and a test that starts `weldctl sim-cell` as a
    subprocess would otherwise spend it inside its start-up timeout. The controller's (~12 s) compile with the
    first Controller."""
    from weldctl.runtime import safety
    from weldctl.sim import plant

    plant._warm_up()
    safety.warm_up()


@pytest.fixture(scope="session")
def cell():
    return load_cell()
