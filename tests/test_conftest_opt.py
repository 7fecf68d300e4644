"""tests/conftest.py's compile setting: -O0 for a test unless it is marked ``xla_opt`` (or
DREAMITATE_TEST_XLA_OPT=1 puts every test at full optimisation); subprocesses get the same."""
import os

import pytest
from jax._src import compiler

FULL_OPT = os.environ.get("DREAMITATE_TEST_XLA_OPT", "0") not in ("0", "", "no", "false")


def test_unmarked_test_compiles_with_most_optimisations_off():
    assert compiler._DISABLE_MOST_OPTIMIZATIONS.value is (not FULL_OPT)
    assert os.environ["JAX_DISABLE_MOST_OPTIMIZATIONS"] == ("0" if FULL_OPT else "1")


@pytest.mark.xla_opt
def test_xla_opt_test_compiles_at_full_optimisation():
    assert compiler._DISABLE_MOST_OPTIMIZATIONS.value is False
    assert os.environ["JAX_DISABLE_MOST_OPTIMIZATIONS"] == "0"
