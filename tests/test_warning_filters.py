"""The suite's warning filters (pyproject.toml): upstream deprecations are shown, every other warning is an error."""

from __future__ import annotations

import warnings

import numpy as np
import pytest


@pytest.mark.parametrize("category", [DeprecationWarning, PendingDeprecationWarning, FutureWarning])
@pytest.mark.parametrize("module", ["numpy._core.fromnumeric", "scipy.sparse", "matplotlib.pyplot", "cgraph_trl.views"])
def test_a_new_deprecation_is_recorded_not_raised(category, module):
    """A deprecation attributed to numpy, scipy, matplotlib or to our module that calls them (numpy's stacklevel
    names the caller) does not fail the test that meets it: a new upstream release cannot break a fresh clone."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.warn_explicit("f is deprecated and will be removed", category, f"{module.replace('.', '/')}.py", 7,
                               module=module)
    assert [warning.category for warning in caught] == [category]


def test_other_warnings_are_errors():
    """A UserWarning (e.g. the kit's CUDA-graph fallback) and numpy's float errors still fail the test."""
    with pytest.raises(UserWarning, match="fallback"):
        warnings.warn("capture failed: fallback to eager updates", UserWarning, stacklevel=1)
    with pytest.raises(RuntimeWarning, match="divide by zero"):
        np.log(np.zeros(1))
