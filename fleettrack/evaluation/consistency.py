"""Is a filter's NEES consistent? The 99 % interval of a mean NEES, honest about correlation.

The NEES we report is per dimension: a consistent filter's sample is chi-square(d) / d
(d = 2, position), and the mean of M *independent* samples is chi-square(M d) / (M d),
whose central 99 % interval is [chi2_ppf(0.005, M d), chi2_ppf(0.995, M d)] / (M d).
Samples of one follower over consecutive steps are not independent: its error moves
slowly. So M is an effective count, n / tau, where n is the number of samples present
and tau the integrated autocorrelation time of the follower's NEES series, estimated
from the data (Geyer's initial monotone sequence). Monte Carlo runs are independent, so they are
pooled: one autocorrelation over all runs, n counting every run's samples. A single run
(`score`, `up`) is the same call with one run. Argued in docs/consistency.md.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fleettrack.core.chi2 import chi2_quantile

CONFIDENCE = 0.99
"""The interval's probability mass: a consistent filter falls outside it 1 % of the time."""
POSITION_DIMS = 2
"""Degrees of freedom of one NEES sample before it is divided by them (x, y)."""


@dataclass(frozen=True)
class NeesCheck:
    """One follower's mean NEES against its interval."""

    mean: float
    lo: float
    hi: float
    samples: int
    """NEES samples present (steps x runs)."""
    tau_steps: float
    """Integrated autocorrelation time of the series, in steps (>= 1)."""

    @property
    def effective_samples(self) -> float:
        return self.samples / self.tau_steps

    @property
    def consistent(self) -> bool:
        return self.lo <= self.mean <= self.hi

    @property
    def overconfident(self) -> bool:
        """Above the interval: the filter claims less error than it has."""
        return self.mean > self.hi


def mean_interval(dof: float, confidence: float = CONFIDENCE) -> tuple[float, float]:
    """The central `confidence` interval of chi-square(dof) / dof: a mean NEES's."""
    if not dof > 0:
        raise ValueError(f"degrees of freedom must be > 0, got {dof}")
    tail = (1.0 - confidence) / 2.0
    return chi2_quantile(tail, dof) / dof, chi2_quantile(1.0 - tail, dof) / dof


def autocorrelation_time(x: np.ndarray) -> float:
    """Integrated autocorrelation time tau = 1 + 2 sum_l rho(l) of the series x (K, R):
    K steps of R independent runs of one process, NaN where a sample is missing.

    rho(l) is pooled over runs, each lag's covariance averaged over the pairs present.
    The sum is Geyer's initial monotone sequence estimator (Statistical Science 7, 1992):
    the sums of adjacent pairs G_m = rho(2m) + rho(2m+1) of a stationary series are
    positive and decreasing, so the sum stops at the first G_m <= 0 and each G_m is
    capped by its predecessor; that keeps the noise of the far lags out without a tuned
    window (Sokal's window with c = 5 ran low on one run: 3-4 % false alarms at 99 %,
    against 1.4-1.8 % with this; docs/consistency.md). At least 1: correlation never
    adds samples.
    """
    K = x.shape[0]
    present = ~np.isnan(x)
    if K < 2 or present.sum() < 2:
        return 1.0
    y = np.where(present, x - x[present].mean(), 0.0)
    nfft = 1 << (2 * K - 1).bit_length()  # no wrap-around: zero-padded to >= 2K
    fy = np.fft.rfft(y, n=nfft, axis=0)
    fm = np.fft.rfft(present.astype(float), n=nfft, axis=0)
    # sum over runs and steps k of y[k] y[k + l] (and the pair counts), l = 0..K-1
    acov = np.fft.irfft((fy * fy.conj()).real.sum(axis=1), n=nfft)[:K]
    pairs = np.rint(np.fft.irfft((fm * fm.conj()).real.sum(axis=1), n=nfft)[:K])
    usable = pairs >= 1
    if acov[0] <= 0.0:  # a constant series: nothing to correlate
        return 1.0
    c = np.where(usable, acov / np.maximum(pairs, 1.0), 0.0)
    rho = c / c[0]
    m = (K - 1) // 2
    G = rho[0:2 * m:2] + rho[1:2 * m + 1:2]  # G_j = rho(2j) + rho(2j+1), j = 0..m-1
    nonpositive = np.nonzero(G <= 0.0)[0]
    G = np.minimum.accumulate(G[:nonpositive[0] if nonpositive.size else m])
    # tau = 1 + 2 sum_{l>=1} rho(l) = -1 + 2 sum_j G_j (rho(0) = 1 counted in G_0)
    return max(1.0, float(-1.0 + 2.0 * G.sum()))


def check_nees(nees: np.ndarray, dims: int = POSITION_DIMS,
               confidence: float = CONFIDENCE) -> NeesCheck | None:
    """One follower's NEES samples (K, R) (per dimension, NaN: none) against the interval
    of their mean; None when there is no sample."""
    samples = int(np.sum(~np.isnan(nees)))
    if samples == 0:
        return None
    mean = float(np.nanmean(nees))
    tau = autocorrelation_time(nees)
    lo, hi = mean_interval(dims * samples / tau, confidence)
    return NeesCheck(mean, lo, hi, samples, tau)


def warning_text(uav: int, nees: float, interval: tuple[float, float]) -> str:
    """The one-line warning for a follower whose NEES lies outside its interval."""
    lo, hi = interval
    what = ("the filter claims less error than it has (target.model = \"adaptive\" or "
            "a larger q_a, or a rule that is consistent at this N)" if nees > hi else
            "the filter claims more error than it has (conservative: q_a or the fusion "
            "rule overstates the uncertainty)")
    return (f"UAV-{uav}'s NEES {nees:.2f} lies outside its {100 * CONFIDENCE:g} % interval "
            f"[{lo:.2f}, {hi:.2f}]: {what}")


ICF_CONSISTENT_UP_TO = 8
"""The largest fleet at which `icf` is known to be consistent (NEES within 0.7-1.3 on the
ring; docs/consistency.md). Beyond it its consensus double counts: measured on the ring
(200 Monte Carlo runs) its NEES is 1.43 at N = 16, 2.68 at N = 32 and 5.47 at N = 64."""

ICF_NEES_MEASURED = {16: 1.43, 32: 2.68, 64: 5.47}


def scale_warning(rule: str, n: int) -> str | None:
    """A one-line warning when `rule` flies a fleet larger than it is known to be
    consistent at (its covariance then claims less error than the estimate has)."""
    if rule != "icf" or n <= ICF_CONSISTENT_UP_TO:
        return None
    known = ", ".join(f"{v:g} at N = {k}" for k, v in ICF_NEES_MEASURED.items())
    return (f"fusion.rule \"icf\" with {n} followers: icf is consistent up to N = "
            f"{ICF_CONSISTENT_UP_TO}; beyond it its NEES grows ({known} on the ring): the "
            f"track claims less error than it has; use rule \"relay\" for an honest "
            f"covariance at this size")
