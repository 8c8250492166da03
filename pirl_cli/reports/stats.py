"""Summaries over seeds, one convention everywhere: the sample standard deviation (ddof = 1).

``pirl compare``, ``pirl reproduce`` and the README's tables report a setting's K seeds as
``mean ± std`` with ``std = sqrt(sum (v - mean)^2 / (K - 1))`` (0 for one seed), next to the
median, because a mean over few seeds with a heavy tail (one failed seed) says little alone.
"""

from __future__ import annotations

import numpy as np

DDOF = 1


def describe(values) -> dict:
    """``{"n", "mean", "std", "median", "min", "max"}`` of the finite ``values``."""
    v = np.asarray(values, dtype=float).ravel()
    v = v[np.isfinite(v)]
    if not v.size:
        return {"n": 0, "mean": float("nan"), "std": float("nan"), "median": float("nan"),
                "min": float("nan"), "max": float("nan")}
    return {"n": int(v.size), "mean": float(v.mean()),
            "std": float(v.std(ddof=DDOF)) if v.size > DDOF else 0.0,
            "median": float(np.median(v)), "min": float(v.min()), "max": float(v.max())}


def mean_std(values, digits: int = 4) -> str:
    """``"mean ± std"`` (ddof = 1) to ``digits`` significant digits (std to 2)."""
    d = describe(values)
    return f"{d['mean']:.{digits}g} ± {d['std']:.2g}"
