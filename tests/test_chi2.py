"""The plain-Python chi-square quantile against scipy.stats (its oracle)."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from scipy.stats import chi2 as scipy_chi2

from fleettrack.core.chi2 import chi2, chi2_cdf, chi2_quantile, chi2_sf
from fleettrack.core.fdi import FdiConfig

PROBS = [1e-12, 1e-6, 1e-3, 0.05, 0.3, 0.5, 0.7, 0.95, 0.999, 1 - 1e-4, 1 - 1e-9, 1 - 1e-12]
DOFS = [0.5, 1, 2, 3, 4, 7, 10, 20, 41, 100, 1000]


@pytest.mark.parametrize("dof", DOFS)
def test_quantile_matches_scipy(dof: float) -> None:
    for p in PROBS:
        assert chi2_quantile(p, dof) == pytest.approx(scipy_chi2.ppf(p, dof), rel=1e-11), p


@pytest.mark.parametrize("dof", DOFS)
def test_cdf_and_sf_match_scipy(dof: float) -> None:
    for x in [1e-6, 0.1, 1.0, dof / 2, dof, 2 * dof + 5, 10 * dof + 50]:
        assert chi2_cdf(x, dof) == pytest.approx(scipy_chi2.cdf(x, dof), rel=1e-11, abs=1e-300)
        assert chi2_sf(x, dof) == pytest.approx(scipy_chi2.sf(x, dof), rel=1e-10, abs=1e-300)


def test_fdi_thresholds_are_scipys() -> None:
    for cfg in [FdiConfig(), FdiConfig(alpha=0.01, window=20, min_samples=3, dof_per_sample=3)]:
        c = np.arange(1, cfg.window + 1)
        want = scipy_chi2.ppf(1.0 - cfg.alpha, cfg.dof_per_sample * c)
        th = cfg.thresholds()
        assert th[0] == np.inf
        np.testing.assert_allclose(th[1:], want, rtol=1e-12)
    np.testing.assert_allclose(chi2.ppf(0.99, [[1, 2], [3, 4]]),
                               scipy_chi2.ppf(0.99, [[1, 2], [3, 4]]), rtol=1e-12)


def test_bad_arguments_are_refused() -> None:
    for p, dof in [(0.0, 2), (1.0, 2), (0.5, 0), (0.5, -1)]:
        with pytest.raises(ValueError):
            chi2_quantile(p, dof)


@pytest.mark.io
def test_the_core_and_the_offline_path_import_no_scipy() -> None:
    """Start-up: scipy.stats took over half a second for one quantile."""
    code = ("import sys; import fleettrack.core.follower, fleettrack.evaluation.montecarlo, "
            "fleettrack.cli; print(sorted(m for m in sys.modules if m.startswith('scipy')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout
    assert out.strip() == "[]"
