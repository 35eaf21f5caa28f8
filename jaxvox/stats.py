"""Small-sample statistics of a co-design grid: exact paired tests, power and verdicts.

    p = sign_flip_p(d)                       # exact one-sided p of mean(d) > 0
    power(effect=0.4, sd=0.7, n=5)           # chance that test rejects at 5 %
    min_detectable(sd=0.7, n=5)              # smallest effect found 80 % of the time
    seeds_needed(effect=0.3, sd=0.7)         # seeds for 80 % power

A grid has one value per seed and arm (the final best fitness, the robots trained to reach a
target); the arms of a seed share generation 0 and the GA's random stream, so the seed is the
pair and the test is the **sign-flip permutation test** of the paired differences, enumerated
exactly (2^n flips) for n <= 16 seeds. Exactness matters at these sizes: with n seeds the
smallest one-sided p is 2^-n, so 4 seeds can never reach p <= 0.05, and with 5 only a grid in
which every seed goes the claim's way does (p = 1/32).

Power is computed for that same test by simulation: n paired differences drawn normal with the
assumed mean and the measured seed-to-seed standard deviation (docs/codesign.md, "Testing the
paper's claims").
"""
from __future__ import annotations

import itertools

import numpy as np

ALPHA = 0.05
POWER = 0.8
EXACT_MAX = 16             # seeds up to which the sign flips are enumerated


def _signs(n: int) -> np.ndarray:
    return np.array(list(itertools.product((1.0, -1.0), repeat=n)))      # (2^n, n)


def sign_flip_p(d, resamples: int = 20_000, seed: int = 0) -> float:
    """One-sided p of the paired sign-flip test of mean(d) > 0: the share of the 2^n sign
    patterns whose mean is at least the observed one (exact for n <= 16, else sampled)."""
    d = np.asarray(d, np.float64)
    if d.ndim != 1 or len(d) == 0 or not np.all(np.isfinite(d)):
        raise ValueError(f"sign_flip_p needs a 1-D array of finite differences, got {d!r}")
    obs = d.mean()
    tol = 1e-12 * max(1.0, abs(obs))
    if len(d) <= EXACT_MAX:
        return float(np.mean(_signs(len(d)) @ d / len(d) >= obs - tol))
    rng = np.random.default_rng(seed)
    flips = (rng.integers(0, 2, (resamples, len(d))) * 2 - 1) @ d / len(d)
    return float((1 + np.sum(flips >= obs - tol)) / (resamples + 1))


def bootstrap_ci(d, resamples: int = 10_000, seed: int = 0) -> tuple[float, float]:
    """95 % percentile bootstrap interval of mean(d) (values resampled with replacement)."""
    d = np.asarray(d, np.float64)
    rng = np.random.default_rng(seed)
    lo, hi = np.quantile(d[rng.integers(0, len(d), (resamples, len(d)))].mean(1),
                         [0.025, 0.975])
    return float(lo), float(hi)


def power(effect: float, sd: float, n: int, alpha: float = ALPHA, sims: int = 4000,
          seed: int = 0) -> float:
    """Chance that `sign_flip_p` <= alpha when n paired differences are normal(effect, sd)
    (its p from every sign pattern up to 12 pairs, from 4096 of them beyond)."""
    if n < 1 or sd < 0:
        raise ValueError(f"power needs n >= 1 and sd >= 0, got n={n}, sd={sd}")
    rng = np.random.default_rng(seed)
    d = effect + sd * rng.standard_normal((sims, n))                  # (sims, n)
    # every sign pattern up to 12 pairs; beyond, 4095 drawn ones and the identity
    signs = _signs(n) if n <= 12 else np.concatenate(
        [np.ones((1, n)), rng.integers(0, 2, (4095, n)) * 2.0 - 1])
    signs, hits = signs.T / n, 0
    step = max(1, 2 ** 22 // 2 ** n)                                  # sims per block
    for i in range(0, sims, step):
        b = d[i:i + step]
        obs = b.mean(1, keepdims=True)
        p = np.mean(b @ signs >= obs - 1e-12 * np.maximum(1.0, np.abs(obs)), axis=1)
        hits += int(np.sum(p <= alpha + 1e-12))
    return hits / sims


def min_detectable(sd: float, n: int, alpha: float = ALPHA, target: float = POWER) -> float:
    """Smallest mean difference the n-seed sign-flip test detects with probability `target`
    (in the units of sd; bisection on `power`, to 1 % of sd). inf where no effect can: with
    2^-n > alpha no sign pattern is significant."""
    if 2.0 ** -n > alpha:
        return float("inf")
    if sd == 0:
        return 0.0
    lo, hi = 0.0, sd
    while power(hi, sd, n, alpha) < target:
        hi *= 2
    while hi - lo > 0.01 * sd:
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if power(mid, sd, n, alpha) < target else (lo, mid)
    return hi


def seeds_needed(effect: float, sd: float, alpha: float = ALPHA, target: float = POWER,
                 n_max: int = EXACT_MAX) -> int | None:
    """Fewest seeds whose sign-flip test finds `effect` with probability `target` (None: more
    than n_max)."""
    for n in range(1, n_max + 1):
        if 2.0 ** -n <= alpha and power(effect, sd, n, alpha) >= target:
            return n
    return None


def verdict(diffs, effect: float, alpha: float = ALPHA) -> dict:
    """The verdict on a claim that paired differences `diffs` (one per pair, the claim's
    direction positive) have a mean of `effect` (the paper's size, in the units of `diffs`):

    * "reproduced": the one-sided sign-flip p <= alpha (an effect in the claim's direction);
    * "not reproduced": the 95 % bootstrap interval lies wholly below `effect` (an effect as
      large as the paper's is ruled out);
    * "undecided at this power": neither.

    With the mean, interval, p, the pairs' sd, the smallest effect this many pairs detect at
    80 % power and the pairs the paper's effect would need."""
    d = np.asarray(diffs, np.float64)
    n = len(d)
    if n < 2:
        return {"verdict": "undecided at this power", "n": n, "mean": None, "ci95": None,
                "p_one_sided": None, "sd": None, "paper_effect": effect,
                "min_detectable": None, "pairs_for_paper_effect": None}
    p = sign_flip_p(d)
    lo, hi = bootstrap_ci(d)
    sd = float(d.std(ddof=1))
    v = ("reproduced" if p <= alpha else "not reproduced" if hi < effect
         else "undecided at this power")
    small = n <= 32
    return {"verdict": v, "n": n, "mean": float(d.mean()), "ci95": [lo, hi],
            "p_one_sided": p, "sd": sd, "paper_effect": effect,
            "min_detectable": min_detectable(sd, n, alpha) if small else None,
            "pairs_for_paper_effect": seeds_needed(effect, sd, alpha)
            if small and sd > 0 and effect > 0 else None}
