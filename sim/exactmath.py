"""glibc-identical double tanh for exact mode (spec §8.4).

XLA's tanh differs from glibc's in the last bits for about half of all inputs, and contact
friction evaluates tanh constantly. Exact mode therefore asks the host's libm (through Python's
`math.tanh`) for the few elements that matter, selected by a mask.
"""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np


def _host_tanh(x, mask):
    x = np.asarray(x)
    out = np.zeros(x.shape, dtype=np.float64)
    m = np.asarray(mask, dtype=bool)
    flat, fm = out.reshape(-1), m.reshape(-1)
    xs = x.reshape(-1)
    for i in np.flatnonzero(fm):
        flat[i] = math.tanh(float(xs[i]))
    return out


def libm_tanh(x: jax.Array, mask: jax.Array) -> jax.Array:
    """tanh(x) exactly as glibc computes it where `mask`, 0 elsewhere."""
    shape = jax.ShapeDtypeStruct(x.shape, jnp.float64)
    return jax.pure_callback(_host_tanh, shape, x, mask, vmap_method="expand_dims")
