"""The benchmarks' statistics: binomial and mean intervals, the bootstrap over whole episodes,
per-arm summaries and the exact McNemar test of paired episodes (scipy's quantiles and
binomial test)."""

from __future__ import annotations

import math

import numpy as np
from scipy import stats
from scipy.stats import binomtest

from benchmarks.arms import label


def wilson_interval(successes: int, n: int, level: float = 0.95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion (z from scipy's normal quantile)."""
    if n == 0:
        return (0.0, 1.0)
    z = float(stats.norm.ppf(0.5 + level / 2))
    p = successes / n
    den = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    # The bounds are exactly 0 at k = 0 and 1 at k = n; round-off must not put p outside.
    lo = 0.0 if successes == 0 else min(p, max(0.0, centre - half))
    hi = 1.0 if successes == n else max(p, min(1.0, centre + half))
    return (lo, hi)


def mean_ci(values, level: float = 0.95) -> tuple[float, float, float]:
    """(mean, low, high): Student-t interval of the mean (scipy's t quantile); nan bounds for
    fewer than 2 values."""
    x = np.asarray([v for v in values if v is not None], dtype=np.float64)
    if x.size == 0:
        return (float("nan"),) * 3
    m = float(x.mean())
    if x.size < 2:
        return (m, float("nan"), float("nan"))
    half = (
        float(stats.t.ppf(0.5 + level / 2, x.size - 1)) * float(x.std(ddof=1)) / math.sqrt(x.size)
    )
    return (m, m - half, m + half)


def cluster_means(values, clusters, n_boot: int, rng: np.random.Generator) -> np.ndarray:
    """(n_boot,) means of ``values`` (N,, finite) over bootstrap resamples that draw whole
    clusters (``clusters`` (N,): the episode of each value) with replacement, so the correlated
    values of one episode count as one draw; the draws come from ``rng``."""
    v = np.asarray(values, dtype=np.float64)
    ids, inv = np.unique(np.asarray(clusters), return_inverse=True)
    sums, counts = np.bincount(inv, weights=v), np.bincount(inv)
    draw = rng.integers(0, len(ids), (n_boot, len(ids)))
    return sums[draw].sum(1) / counts[draw].sum(1)


def summarise(episodes: list[dict]) -> dict:
    """Per-predictor summary of episode records (the JSON "summary" entry)."""
    n = len(episodes)
    k = sum(bool(e["success"]) for e in episodes)
    plan = np.concatenate([np.asarray(e["plan_ms"], dtype=np.float64) for e in episodes])
    pos = mean_ci([100 * e["pos_err_m"] for e in episodes])
    yaw = mean_ci([e["yaw_err_deg"] for e in episodes])
    return {
        "episodes": n,
        "success_rate": k / n if n else float("nan"),
        "success_ci": list(wilson_interval(k, n)),
        # Ever within the tolerances (differs from success under --success-rule final;
        # records from before the field count their success).
        "reached_rate": sum(bool(e.get("reached", e["success"])) for e in episodes) / n
        if n
        else float("nan"),
        "pos_err_cm": pos[0],
        "pos_err_cm_ci": [pos[1], pos[2]],
        "yaw_err_deg": yaw[0],
        "yaw_err_deg_ci": [yaw[1], yaw[2]],
        "slip_per_episode": float(np.mean([e["slip_events"] for e in episodes])),
        "contact_losses_per_episode": float(
            np.mean([e.get("contact_losses", 0) for e in episodes])
        ),
        "filter_fallbacks": float(np.mean([e["filter_fallbacks"] for e in episodes])),
        "plan_ms_median": float(np.median(plan)) if plan.size else float("nan"),
        "plan_ms_p95": float(np.percentile(plan, 95)) if plan.size else float("nan"),
        "filter_interventions": float(np.mean([e["filter_interventions"] for e in episodes])),
        "steps": float(np.mean([e["steps"] for e in episodes])),
    }


def mcnemar(a: list[bool], b: list[bool]) -> dict:
    """Exact McNemar test of two predictors' successes on the same paired episodes: the
    discordant pairs (a only, b only) against a fair coin, two-sided (scipy's binomtest).
    Returns {"n", "a_only", "b_only", "p_value"}; p = 1 without discordant pairs."""
    if len(a) != len(b):
        raise ValueError(f"paired test needs equal lengths, got {len(a)} and {len(b)}")
    a_only = sum(bool(x) and not bool(y) for x, y in zip(a, b, strict=True))
    b_only = sum(bool(y) and not bool(x) for x, y in zip(a, b, strict=True))
    d = a_only + b_only
    p = 1.0 if d == 0 else float(binomtest(a_only, d, 0.5).pvalue)
    return {"n": len(a), "a_only": a_only, "b_only": b_only, "p_value": p}


def paired_tests(records: list[dict], predictors: list[str]) -> dict:
    """McNemar for every pair of predictors over the episodes both ran (one group)."""
    by = {
        p: {r["episode"]: r["success"] for r in records if r["predictor"] == p} for p in predictors
    }
    out = {}
    for i, pa in enumerate(predictors):
        for pb in predictors[i + 1 :]:
            common_eps = sorted(set(by[pa]) & set(by[pb]))
            out[f"{label(pa)} vs {label(pb)}"] = mcnemar(
                [by[pa][e] for e in common_eps], [by[pb][e] for e in common_eps]
            )
    return out
