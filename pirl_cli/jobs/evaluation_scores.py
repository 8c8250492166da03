"""The scores of ``pirl evaluate`` that are pure functions of arrays: an MSE against Monte Carlo
with the standard error of the MC noise in it (:func:`mse_with_se`), and the coverage of an
ensemble's uncertainty bands (:func:`calibration`)."""

from __future__ import annotations

import numpy as np

CALIBRATION_LEVELS = (0.5, 0.68, 0.8, 0.9, 0.95)


def mse_with_se(est: np.ndarray, mc: np.ndarray, se: np.ndarray,
                mask: np.ndarray | None = None) -> tuple[float, float, float]:
    """``(mean (est - mc)^2, its MC standard error, noise floor mean(se^2))``, over the states
    where ``mask`` holds (all by default); NaNs for an empty mask."""
    d = (np.asarray(est) - np.asarray(mc)).ravel()
    se = np.asarray(se).ravel()
    if mask is not None:
        d, se = d[np.asarray(mask).ravel()], se[np.asarray(mask).ravel()]
    if d.size == 0:
        return float("nan"), float("nan"), float("nan")
    return (float(np.mean(d**2)), float(np.sqrt(np.sum((2 * d * se) ** 2)) / d.size),
            float(np.mean(se**2)))


def calibration(values: np.ndarray, exact: np.ndarray, levels=CALIBRATION_LEVELS) -> dict:
    """How often the exact value lies inside the members' uncertainty bands.

    ``values [K, S]`` (members' estimates at S states), ``exact [S]``. Two bands per state:

    - ``[min_k, max_k]``: if the exact value is the median of the members' error distribution
      (unbiased members with symmetric errors), all K estimates fall on one side of it with
      probability ``2 * 2^-K``, so it lies inside with probability ``1 - 2^(1 - K)``
      (``band_nominal``);
    - the Student-t interval of the ensemble mean, ``mean +- t_{K-1, (1 + p) / 2} s / sqrt(K)``
      (``s`` the standard deviation over members, ddof = 1) for each nominal level ``p``: its
      coverage is ``p`` if the members are unbiased, independent, normal estimates; below ``p``
      where they share a bias.
    """
    from scipy.stats import t as student_t

    K = values.shape[0]
    lo, hi = values.min(0), values.max(0)
    mean, sd = values.mean(0), values.std(0, ddof=1)
    cover = []
    for p in levels:
        half = float(student_t.ppf(0.5 * (1.0 + p), K - 1)) * sd / np.sqrt(K)
        cover.append(float(np.mean(np.abs(exact - mean) <= half)))
    return {"levels": list(levels), "coverage": cover,
            "band_coverage": float(np.mean((exact >= lo) & (exact <= hi))),
            "band_nominal": 1.0 - 2.0 ** (1 - K), "points": int(exact.size)}
