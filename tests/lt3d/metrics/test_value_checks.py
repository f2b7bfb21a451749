"""The per-box value checks (rule 7 of the submission reader), compiled, against numpy.

``box_passes`` decides the common case (a box that passes every check) in one branch-free test;
only the boxes it rejects go through ``box_failures`` check by check. Both the reader's pass and
the evaluation's pass (which also computes the ego distances) must report, per check, the first
failing box exactly as the plain definitions do, whatever the special values (NaN, infinities,
zeros of both signs, subnormals, squares that overflow or underflow).
"""

from __future__ import annotations

import numpy as np
import pytest

from lt3d.io.submission import VALUE_CHECKS, failed_value_checks
from lt3d.metrics.kernels import CHECKS, check_predictions

SPECIAL = np.array([np.nan, np.inf, -np.inf, 0.0, -0.0, 5e-324, 1e-200, 1e200, 1.7e308, -1.0,
                    -5e-324, 2.0])


def _reference(vals: np.ndarray) -> list[int]:
    """First failing row of each check, from the checks' definitions (numpy, row by row)."""
    out = [-1] * len(VALUE_CHECKS)
    with np.errstate(over="ignore", under="ignore", invalid="ignore"):
        for i, row in enumerate(vals):
            s, t, w, q, v = row[12], row[0:3], row[3:6], row[6:10], row[10:12]
            fails = [
                not np.isfinite(s),
                not np.isfinite(t).all(),
                not np.isfinite(w).all(),
                bool((w <= 0).any()),
                not np.isfinite(q).all(),
                bool(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3] == 0),
                bool(np.isinf(v).any()),
            ]
            for k, f in enumerate(fails):
                if f and out[k] < 0:
                    out[k] = i
    return out


@pytest.mark.parametrize("seed", range(4))
def test_first_failures_match_the_definitions(seed: int) -> None:
    rng = np.random.default_rng(seed)
    assert tuple(c for c, _, _ in VALUE_CHECKS) == CHECKS
    for _ in range(150):
        m = int(rng.integers(1, 40))
        vals = rng.uniform(0.1, 3.0, (m, 13))
        for _ in range(int(rng.integers(0, 5))):
            vals[rng.integers(0, m), rng.integers(0, 13)] = rng.choice(SPECIAL)
        if rng.random() < 0.2:  # a quaternion of tiny (or huge) components
            vals[rng.integers(0, m), 6:10] = rng.choice([1e-170, 1e-200, 1e160, 1e200])
        expected = _reference(vals)
        got = failed_value_checks(vals[:, 12], vals[:, 0:3], vals[:, 3:6], vals[:, 6:10],
                                  vals[:, 10:12])
        assert got == expected
        bad, ego = check_predictions(vals[:, 12], vals[:, 0:3], vals[:, 3:6], vals[:, 6:10],
                                     vals[:, 10:12], np.zeros(m, dtype=np.int64),
                                     np.zeros((1, 3)))
        assert bad.tolist() == expected
        with np.errstate(over="ignore", invalid="ignore"):
            assert np.array_equal(ego, np.sqrt(vals[:, 0] ** 2 + vals[:, 1] ** 2),
                                  equal_nan=True)
