"""The project's numpy statistics against scikit-learn and scipy, where they are installed (the `test` extra
installs both; the project itself depends on neither): MI, NMI, AMI, Wilson, exact McNemar."""

import numpy as np
import pytest

from analysis import mutual_information as inf
from analysis import proportions

metrics = pytest.importorskip("sklearn.metrics")
stats = pytest.importorskip("scipy.stats")


def label_pairs(rng, count):
    """Random label pairs of every shape the alignment meets: few or many labels, few or many chunks, related
    or not, one labelling sometimes constant."""
    for _ in range(count):
        n, ka, kb = int(rng.integers(2, 300)), int(rng.integers(1, 9)), int(rng.integers(1, 9))
        a = rng.integers(ka, size=n)
        b = np.where(rng.random(n) < rng.random(), a % kb, rng.integers(kb, size=n))
        yield a, b


def test_mi_nmi_ami_match_sklearn():
    rng = np.random.default_rng(0)
    for a, b in label_pairs(rng, 400):
        t = inf.contingency(a, b)
        assert inf.mutual_info(t) == pytest.approx(metrics.mutual_info_score(a, b), abs=1e-12)
        assert inf.nmi(t) == pytest.approx(metrics.normalized_mutual_info_score(a, b), abs=1e-12)
        assert inf.ami(t) == pytest.approx(metrics.adjusted_mutual_info_score(a, b), abs=1e-10)
    # the 0/0 cases: both constant, or identical singletons (1, sklearn's convention); one constant (0)
    for same in ([0, 1], [0, 1, 2], [3, 1, 0, 2]):
        assert inf.ami(inf.contingency(same, same)) == metrics.adjusted_mutual_info_score(same, same) == 1.0
    assert inf.ami(inf.contingency([0, 0, 0], [1, 1, 1])) == 1.0
    assert metrics.adjusted_mutual_info_score([0, 0, 0], [1, 1, 1]) == 1.0
    assert inf.ami(inf.contingency([0, 0, 0], [0, 1, 2])) == pytest.approx(
        metrics.adjusted_mutual_info_score([0, 0, 0], [0, 1, 2]), abs=1e-12
    )


def test_wilson_matches_scipy():
    for k, n in [(0, 10), (5, 10), (10, 10), (51, 100), (61, 100), (3, 500), (377, 500)]:
        ci = stats.binomtest(k, n).proportion_ci(0.95, method="wilson")
        assert proportions.wilson(k, n) == pytest.approx([ci.low, ci.high], abs=1e-12)


def test_exact_mcnemar_and_the_one_sided_binomial_match_scipy():
    rng = np.random.default_rng(1)
    for _ in range(50):
        n = int(rng.integers(1, 60))
        x = rng.random(n) < 0.7
        y = np.where(rng.random(n) < 0.6, x, rng.random(n) < 0.5)
        a, b = dict(enumerate(x.tolist())), dict(enumerate(y.tolist()))
        r = proportions.paired(a, b)
        d = r["first_only"] + r["second_only"]
        want = stats.binomtest(r["first_only"], d, 0.5).pvalue if d else 1.0
        assert r["mcnemar_exact_p"] == pytest.approx(want, abs=1e-12)
    for k, n in [(51, 100), (60, 100), (0, 5), (5, 5)]:
        want = stats.binomtest(k, n, 0.5, "greater").pvalue
        assert proportions.binomial_upper_p(k, n) == pytest.approx(want, abs=1e-12)
