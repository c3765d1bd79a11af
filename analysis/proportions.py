"""Proportions and their intervals: success rates (Wilson), two policies on the same episodes (exact McNemar,
Newcombe's paired interval), and the episodes a claim about them needs. Read by experiments/publish.py (the
offline recipe's claims), analysis/interventions.py (recovery) and sim/skill_detector.py (agreement).

Wilson 95% interval of k successes in n, z = Phi^-1(0.975) = 1.959963984540054 (Z95):
    centre = (k + z^2/2) / (n + z^2),  half = z / (n + z^2) * sqrt(k (n - k) / n + z^2 / 4)
"""

import math

import numpy as np

Z95 = 1.959963984540054  # Phi^-1(0.975): the two-sided 95% normal quantile, exactly (1.96 is its rounding)


def wilson(k, n, z=Z95):
    """(low, high) Wilson score interval of a binomial proportion k/n (the module docstring's formula)."""
    if n == 0:
        return [0.0, 1.0]
    centre = (k + z * z / 2) / (n + z * z)
    half = z / (n + z * z) * math.sqrt(k * (n - k) / n + z * z / 4)
    return [max(0.0, centre - half), min(1.0, centre + half)]


def cell(outcomes):
    """Success outcomes (bools) -> {k, n, rate, wilson95}."""
    v = [bool(x) for x in outcomes]
    return {
        "k": int(sum(v)),
        "n": len(v),
        "rate": float(np.mean(v)) if v else 0.0,
        "wilson95": wilson(sum(v), len(v)),
    }


def paired(a, b):
    """Two policies' outcomes {episode: success} on the same episodes (same init state and noise seed): the
    counts, the exact McNemar p: two-sided binomial(n_a_only + n_b_only, 1/2) on the discordant pairs,
    p = min(1, 2 P(X <= min(n_a_only, n_b_only))), and the paired 95% interval for rate(a) - rate(b)."""
    keys = sorted(set(a) & set(b))
    a_only, b_only = sum(a[x] and not b[x] for x in keys), sum(b[x] and not a[x] for x in keys)
    both = sum(a[x] and b[x] for x in keys)
    n = a_only + b_only
    p = min(1.0, 2 * sum(math.comb(n, i) for i in range(min(a_only, b_only) + 1)) / 2**n)
    return {
        "episodes": len(keys),
        "both": int(both),
        "first_only": int(a_only),
        "second_only": int(b_only),
        "same_outcome": len(keys) - n,
        "mcnemar_exact_p": p,
        "difference": (a_only - b_only) / len(keys) if keys else 0.0,
        "difference_ci95_newcombe": paired_difference_ci(both, a_only, b_only, len(keys) - n - both),
    }


def paired_difference_ci(both, first_only, second_only, neither, z=Z95):
    """95% interval for p1 - p2 of paired binary outcomes (p1 = first's success rate, p2 = second's), Newcombe
    (1998, Stat Med 17:2635, method 10: the hybrid score interval). With a, b, c, d = both, first only, second
    only, neither and n their sum: p1 = (a + b) / n, p2 = (a + c) / n, [l_i, u_i] their Wilson intervals and
    phi = (a d - b c) / sqrt((a + b)(c + d)(a + c)(b + d)) (0 when a margin is empty),
        low  = (p1 - p2) - sqrt((p1 - l1)^2 - 2 phi (p1 - l1)(u2 - p2) + (u2 - p2)^2)
        high = (p1 - p2) + sqrt((u1 - p1)^2 - 2 phi (u1 - p1)(p2 - l2) + (p2 - l2)^2)
    Within [-1, 1]; 95% coverage at 100 pairs in simulation (tests/test_offline.py). Its known corner: with
    no discordant pair (b = c = 0) phi = 1 and each half-width shrinks to the difference of the two Wilson
    half-widths, [0, 0] at p1 = p2 = 1/2: read it beside the discordant counts."""
    a, b, c, d = both, first_only, second_only, neither
    n = a + b + c + d
    if n == 0:
        return [-1.0, 1.0]
    p1, p2 = (a + b) / n, (a + c) / n
    (l1, u1), (l2, u2) = wilson(a + b, n, z), wilson(a + c, n, z)
    den = (a + b) * (c + d) * (a + c) * (b + d)
    phi = (a * d - b * c) / math.sqrt(den) if den > 0 else 0.0
    low = p1 - p2 - math.sqrt(max(0.0, (p1 - l1) ** 2 - 2 * phi * (p1 - l1) * (u2 - p2) + (u2 - p2) ** 2))
    high = p1 - p2 + math.sqrt(max(0.0, (u1 - p1) ** 2 - 2 * phi * (u1 - p1) * (p2 - l2) + (p2 - l2) ** 2))
    return [max(-1.0, low), min(1.0, high)]


def binomial_upper_p(k, n, p0=0.5):
    """Exact one-sided (upper tail) binomial p = P(X >= k), X ~ Bin(n, p0): is the rate above p0?"""
    return float(sum(math.comb(n, i) * p0**i * (1 - p0) ** (n - i) for i in range(k, n + 1)))


def rate_power(n, rate, target=0.5, z=Z95):
    """P(Wilson 95% lower bound >= target) for X ~ Bin(n, rate). The bound reaches the target exactly when the
    score test rejects p = target on the upper side: k >= n t + z sqrt(n t (1 - t)), so the power is an exact
    binomial tail P(X >= k_min)."""
    k_min = math.ceil(n * target + z * math.sqrt(n * target * (1 - target)) - 1e-9)
    k = np.arange(k_min, n + 1)
    if len(k) == 0:
        return 0.0
    if rate >= 1.0:
        return 1.0
    log_pmf = (
        (
            math.lgamma(n + 1)
            - np.array([math.lgamma(i + 1) + math.lgamma(n - i + 1) for i in k])
            + k * math.log(rate)
            + (n - k) * math.log1p(-rate)
        )
        if rate > 0
        else np.full(len(k), -np.inf)
    )
    return float(np.exp(log_pmf).sum())


def episodes_for_rate(rate, target=0.5, power=0.8, n_max=5000):
    """Fewest episodes n with rate_power(n, rate, target) >= power (the power saw-tooths in n, so this is the
    first such n, not a threshold beyond which it always holds); None if none up to n_max."""
    if rate <= target:
        return None
    return next((n for n in range(1, n_max + 1) if rate_power(n, rate, target) >= power), None)


def episodes_for_paired_margin(difference, discordant, margin=0.10, power=0.8, z=Z95):
    """Pairs n for the paired 95% lower bound of MoE - dense to clear -margin with probability `power`, if the
    true difference is `difference` and a share `discordant` of the pairs differ (normal approximation: each
    pair gives D in {+1, 0, -1}, var D = discordant - difference^2, so n = (z + z_power)^2 var D /
    (difference + margin)^2). None when difference <= -margin: no n shows non-inferiority then."""
    from statistics import NormalDist

    if difference <= -margin:
        return None
    var = discordant - difference**2
    return math.ceil((z + NormalDist().inv_cdf(power)) ** 2 * var / (difference + margin) ** 2)
