"""Small shared helpers for the tests."""
import numpy as np


def rel_l2(a, b) -> float:
    """Relative L2 error ``|a - b| / |b|`` in float64."""
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    return float(np.linalg.norm(a - b) / np.linalg.norm(b))
