"""Exact mode's glibc tanh and emulated FMA against the host's libm."""
import math
from fractions import Fraction

import jax
import jax.numpy as jnp
import numpy as np

import sim
from sim.exactmath import CONSTANT_VALUES, fma, glibc_tanh, no_contraction, runtime_zero


def _inputs(n=20000, seed=0):
    rng = np.random.default_rng(seed)
    parts = [rng.standard_normal(n) * s for s in (1e-9, 1e-3, 0.1, 0.5, 1.0, 3.0, 10.0, 30.0)]
    parts += [rng.uniform(0.17, 0.52, n), rng.uniform(0.5, 2.0, n),
              rng.uniform(-1, 1, n) * np.exp(rng.uniform(-40, 4, n))]
    return np.concatenate(parts)


def test_glibc_tanh_is_bit_identical_to_libm():
    x = _inputs()
    f = jax.jit(no_contraction(glibc_tanh, lambda v, c: runtime_zero(c)),
                compiler_options=sim.EXACT_COMPILER_OPTIONS)
    out = np.asarray(f(jnp.asarray(x), jnp.asarray(CONSTANT_VALUES)))
    ref = np.array([math.tanh(v) for v in x])
    assert np.array_equal(out, ref), f"{np.sum(out != ref)} of {len(x)} differ"
    assert np.mean(np.asarray(jnp.tanh(x)) != ref) > 0.1      # XLA's own tanh would not do


def test_emulated_fma_rounds_once():
    rng = np.random.default_rng(1)
    a, b, c = rng.standard_normal((3, 5000))
    i = CONSTANT_VALUES.index(134217729.0)
    g = no_contraction(lambda a, b, c, k: fma(a, b, c, k[i]), lambda a, b, c, k: runtime_zero(k))
    f = jax.jit(g, compiler_options=sim.EXACT_COMPILER_OPTIONS)
    out = np.asarray(f(a, b, c, jnp.asarray(CONSTANT_VALUES)))
    exact = [float(Fraction(x) * Fraction(y) + Fraction(z)) for x, y, z in zip(a, b, c)]
    assert np.array_equal(out, np.asarray(exact))
    assert np.mean(a * b + c != np.asarray(exact)) > 0.01     # two roundings differ often
