"""jaxvox.stats: the exact sign-flip test, its power and the verdict rule, against hand counts
and closed forms."""
from __future__ import annotations

import math

import numpy as np
import pytest

from jaxvox import stats


def test_sign_flip_p_counts_the_patterns_by_hand():
    # all positive: only the identity reaches the observed mean (1 of 2^n)
    assert stats.sign_flip_p([1.0, 2.0, 3.0, 4.0, 5.0]) == 1 / 32
    # one negative (-0.5): flipping it raises the mean, so 2 of 32 patterns are >= observed
    assert stats.sign_flip_p([1.0, 2.0, 3.0, 4.0, -0.5]) == 2 / 32
    # [3, -1]: means of (3,-1) (-3,-1) (3,1) (-3,1) are 1, -2, 2, -1: two are >= 1
    assert stats.sign_flip_p([3.0, -1.0]) == 0.5
    # symmetric about 0 for zeros: every pattern ties
    assert stats.sign_flip_p([0.0, 0.0, 0.0]) == 1.0
    # beyond the exact range: a sampled p close to the normal approximation
    d = np.linspace(-0.5, 1.5, 24)
    z = d.mean() / (np.sqrt(np.sum(d ** 2)) / len(d))
    assert stats.sign_flip_p(d) == pytest.approx(0.5 * math.erfc(z / 2 ** 0.5), abs=0.01)
    with pytest.raises(ValueError, match="finite"):
        stats.sign_flip_p([1.0, float("nan")])


def test_power_has_its_closed_form_at_five_seeds():
    # with 5 pairs only the all-positive pattern is significant at 5 %, so the power is
    # P(every difference > 0) = Phi(effect / sd) ** 5
    for effect in (0.5, 1.0, 2.0):
        want = (0.5 * math.erfc(-effect / 2 ** 0.5)) ** 5
        assert stats.power(effect, 1.0, 5, sims=20_000) == pytest.approx(want, abs=0.01)
    assert stats.power(5.0, 1.0, 4) == 0.0                 # 1/16 > 0.05: never significant
    assert stats.min_detectable(1.0, 4) == math.inf
    # Phi(x) = 0.8 ** (1/5) at x = 1.70: the smallest effect found 80 % of the time
    assert stats.min_detectable(1.0, 5) == pytest.approx(1.70, abs=0.03)
    # more seeds detect less; sd scales the effect
    assert stats.min_detectable(1.0, 10) < stats.min_detectable(1.0, 6)
    assert stats.min_detectable(2.0, 8) == pytest.approx(2 * stats.min_detectable(1.0, 8),
                                                         rel=0.03)
    assert stats.seeds_needed(1.0, 1.0) == 8 and stats.seeds_needed(0.05, 1.0) is None


def test_verdicts():
    up = stats.verdict([0.1, 0.2, 0.3, 0.4, 0.5], effect=0.3)
    assert up["verdict"] == "reproduced" and up["p_one_sided"] == 1 / 32
    assert up["ci95"][0] > 0 and up["n"] == 5
    down = stats.verdict([-0.1, 0.02, -0.3, 0.04, -0.05], effect=0.3)
    assert down["verdict"] == "not reproduced" and down["ci95"][1] < 0.3
    unsure = stats.verdict([-0.1, 0.2, -0.3, 0.4, 0.5], effect=0.3)
    assert unsure["verdict"] == "undecided at this power"
    assert unsure["min_detectable"] > unsure["mean"]
    assert unsure["pairs_for_paper_effect"] > 5
    assert stats.verdict([1.0], effect=0.3)["verdict"] == "undecided at this power"
