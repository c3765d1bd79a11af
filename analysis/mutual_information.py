"""Information between two labellings (experts vs skills), its nulls and intervals; numpy only.

C[e, s] = #{items with label e in one labelling and s in the other}; N = sum C; a = C.sum(1), b = C.sum(0).
    I      = sum_es C/N log(N C / (a_e b_s))          plug-in mutual information, nats
    NMI    = I / mean(H(a), H(b))                      arithmetic normalisation (sklearn's default)
    AMI    = (I - E[I]) / (mean(H(a), H(b)) - E[I])    E[I] under the permutation model (Vinh et al. 2010)
    I(E; S | B) = sum_b P(b) I(E; S | B = b)
Checked against sklearn's documented values and an exact enumeration (tests/test_alignment.py), and against
sklearn itself where it is installed (tests/test_crosscheck.py); sklearn is not a dependency.
Every p-value here is one-sided (upper tail): p = (1 + #{null >= observed}) / (1 + N) over N null draws.
"""

import numpy as np


def contingency(experts, skills, num_experts=None, num_skills=None):
    """(E, S) int table: C[e, s] = number of chunks routed to expert e whose skill is s."""
    experts, skills = np.asarray(experts, dtype=np.int64), np.asarray(skills, dtype=np.int64)
    E = int(num_experts if num_experts is not None else experts.max(initial=-1) + 1)
    S = int(num_skills if num_skills is not None else skills.max(initial=-1) + 1)
    return np.bincount(experts * S + skills, minlength=E * S).reshape(E, S)


def _entropy(counts):
    p = np.asarray(counts, dtype=np.float64).ravel()
    p = p[p > 0] / p.sum()
    return float(-(p * np.log(p)).sum())


def mutual_info(table):
    """I(E; S) in nats of the empirical joint distribution (the plug-in estimate)."""
    t = np.asarray(table, dtype=np.float64)
    n = t.sum()
    if n == 0:
        raise ValueError("empty contingency table: no chunks to score")
    outer = np.outer(t.sum(1), t.sum(0))  # a_i b_j
    nz = t > 0
    return max(0.0, float((t[nz] / n * np.log(n * t[nz] / outer[nz])).sum()))


def nmi(table):
    """Normalised mutual information I / mean(H(E), H(S)) (arithmetic, sklearn's default), in [0, 1].

    Both marginals constant (one expert, one skill) is perfect agreement: 1. One of them constant
    with the other not: 0 (knowing a constant tells nothing).
    """
    t = np.asarray(table)
    mi = mutual_info(t)  # raises on an empty table
    he, hs = _entropy(t.sum(1)), _entropy(t.sum(0))
    return 1.0 if he == 0 and hs == 0 else mi / ((he + hs) / 2)


def expected_mutual_info(table):
    """E[I] under the permutation (hypergeometric) model: marginals a_i, b_j fixed, pairing random.

        E[I] = sum_ij sum_{n=max(1, a_i+b_j-N)}^{min(a_i, b_j)} n/N log(N n / (a_i b_j)) P(n | a_i, b_j, N)
        P(n) = a_i! b_j! (N-a_i)! (N-b_j)! / (N! n! (a_i-n)! (b_j-n)! (N-a_i-b_j+n)!)
    (Vinh, Epps & Bailey 2010; the n = 0 terms vanish). Log-factorials from a cumulative sum of logs.
    """
    t = np.asarray(table, dtype=np.int64)
    N = int(t.sum())
    a, b = t.sum(1), t.sum(0)
    a, b = a[a > 0], b[b > 0]
    lf = np.concatenate([[0.0], np.cumsum(np.log(np.arange(1, N + 1)))])  # lf[k] = log k!
    A, B = np.repeat(a, len(b))[:, None], np.tile(b, len(a))[:, None]  # (P, 1) every (i, j) pair
    n = np.arange(1, int(min(a.max(), b.max())) + 1)[None]  # (1, K)
    ok = (n >= np.maximum(1, A + B - N)) & (n <= np.minimum(A, B))  # (P, K) the support of P(n)
    m = np.where(ok, n, 1)  # keeps every log-factorial index in range; masked out below
    logp = (
        lf[A]
        + lf[B]
        + lf[N - A]
        + lf[N - B]
        - lf[N]
        - lf[m]
        - lf[np.maximum(A - m, 0)]
        - lf[np.maximum(B - m, 0)]
        - lf[np.clip(N - A - B + m, 0, N)]
    )
    term = m / N * (np.log(N) + np.log(m) - np.log(A) - np.log(B)) * np.exp(logp)
    return float(np.where(ok, term, 0.0).sum())


def ami(table):
    """Adjusted mutual information (I - E[I]) / (mean(H(E), H(S)) - E[I]): 0 at chance, 1 when perfect.

    0/0 cases, explicit (sklearn's conventions, so tests/test_crosscheck.py matches it): both labellings
    constant (H(E) = H(S) = I = E[I] = 0) is perfect agreement, 1; so is every pairing scoring the observed
    I (I = E[I] = mean(H): identical all-singleton labellings), where rounding gave (tiny) / (tiny), -2.2
    for three singletons. A constant router is not "aligned" for all that: alignment.py reads AMI beside its
    excess over the nulls, which is 0 in both cases. Otherwise the denominator keeps its sign but is at
    least 1e-16 in size.
    """
    t = np.asarray(table)
    a, b = t.sum(1), t.sum(0)
    if (a > 0).sum() == (b > 0).sum() <= 1:
        return 1.0
    mi, emi = mutual_info(t), expected_mutual_info(t)
    den = (_entropy(a) + _entropy(b)) / 2 - emi
    if abs(den) < 1e-12 and abs(mi - emi) < 1e-12:
        return 1.0
    den = min(den, -1e-16) if den < 0 else max(den, 1e-16)
    return (mi - emi) / den


def conditional_mi(experts, skills, strata):
    """I(E; S | B) = sum_b P(b) I(E; S | B = b): what the expert says of the skill beyond the stratum b
    (here the time bin: the part of the alignment that is not phase). Plug-in, nats."""
    experts, skills, strata = (np.asarray(x, dtype=np.int64) for x in (experts, skills, strata))
    E, S = experts.max() + 1, skills.max() + 1
    return float(
        sum(
            (strata == b).mean() * mutual_info(contingency(experts[strata == b], skills[strata == b], E, S))
            for b in np.unique(strata)
        )
    )


def purity(table):
    """Share of chunks whose expert's majority skill is their own skill."""
    table = np.asarray(table)
    return float(table.max(1).sum() / table.sum())


def inverse_purity(table):
    """Share of chunks whose skill's majority expert is their own expert."""
    table = np.asarray(table)
    return float(table.max(0).sum() / table.sum())


def kmeans(x, k, seed=0, iters=50, restarts=10):
    """Lloyd's k-means on rows of x (N, D) -> labels (N,): the lowest-inertia sum_i |x_i - c_(label i)|^2 of
    `restarts` k-means++ starts (sklearn's n_init=10). One start is a noisy baseline: on 555 libero_10
    chunks its AMI with skill ranged 0.15-0.27 over ten seeds."""
    rng = np.random.default_rng(seed)
    runs = [lloyd(x, k, rng, iters) for _ in range(restarts)]
    return min(runs, key=lambda r: r[1])[0]


def lloyd(x, k, rng, iters):
    """One k-means++ start and up to `iters` Lloyd steps -> (labels (N,), inertia)."""
    centres = [x[rng.integers(len(x))]]
    for _ in range(1, k):
        d = np.min([((x - c) ** 2).sum(1) for c in centres], axis=0)
        centres.append(x[rng.choice(len(x), p=d / d.sum())] if d.sum() > 0 else x[rng.integers(len(x))])
    centres = np.stack(centres)
    for _ in range(iters):
        labels = ((x[:, None] - centres[None]) ** 2).sum(-1).argmin(1)
        new = np.stack([x[labels == j].mean(0) if (labels == j).any() else centres[j] for j in range(k)])
        if np.allclose(new, centres):
            break
        centres = new
    labels = ((x[:, None] - centres[None]) ** 2).sum(-1).argmin(1)  # the final centres' assignment
    return labels, float(((x - centres[labels]) ** 2).sum())


# ---- nulls and intervals for these measures
def null_summary(observed, null):
    """Mean, standard deviation, 95th percentile of the null draws, and the observed value's one-sided
    (upper tail) permutation p = (1 + #{null >= observed}) / (1 + N), ties counted against (1e-12 slack).

    excess = observed - mean is the chance-corrected value for the structure the null keeps (runs, task,
    phase): an i.i.d. adjustment such as AMI's E[I] leaves sticky labels above 0, this reads 0 there; z is
    excess / sd (sd 0: z is 0 if the excess is 0, else None: no spread to scale by)."""
    null = np.asarray(null, dtype=np.float64)
    mean, sd = float(null.mean()), float(null.std(ddof=1)) if len(null) > 1 else 0.0
    excess = float(observed) - mean
    z = excess / sd if sd > 0 else (0.0 if abs(excess) < 1e-12 else None)
    return {
        "observed": float(observed),
        "mean": mean,
        "sd": sd,
        "p95": float(np.percentile(null, 95)),
        "excess": excess,
        "z": z,
        "p": float((1 + (null >= observed - 1e-12).sum()) / (1 + len(null))),
        "n": int(len(null)),
        "p_rule": "one-sided (upper tail), p = (1 + #{null >= observed}) / (1 + N)",
    }


def interval(observed, resamples):
    """95% bootstrap interval with the spread of the resamples around the estimate: x + (q - mean(x*)),
    q the 2.5 and 97.5 percentiles of the resamples x*; their mean is reported too.

    Resampling whole episodes repeats some of them, and a repeated episode looks like association to an
    information measure (N grows, the structure does not), so the resamples sit above the estimate even
    where it has no bias (AMI at chance; tests/test_alignment.py). The percentile interval would keep that
    shift and the basic one (2x - q) double it in the other direction; this one only borrows the spread.
    """
    lo, hi = np.percentile(resamples, [2.5, 97.5])
    m = float(np.mean(resamples))
    return {"ci": [float(observed + lo - m), float(observed + hi - m)], "resample_mean": m}


def within_strata(strata, rng):
    """Index array permuting chunks only within each stratum (time bin): keeps P(expert | bin).

    No longer a published null: it makes chunks exchangeable within a bin, which routing's runs are not
    (a sticky expert's chunks come in runs). Sticky skill-free experts reject against it in most replications
    and a clock with other bin edges looks "beyond time" (tests/test_nulls.py keeps that failure in view);
    alignment.py tests the CMI against Chunks.skill_swaps instead."""
    idx = np.arange(len(strata))
    for b in np.unique(strata):
        sel = np.flatnonzero(strata == b)
        idx[sel] = rng.permutation(sel)
    return idx
