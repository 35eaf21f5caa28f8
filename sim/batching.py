"""Helpers for code under `jax.vmap`: values batched wherever another value is, so that a
`lax.scan`'s carry starts batched (used by the simulator's rollouts, the env rollouts and PPO).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp


def false_like(x) -> jax.Array:
    """A False computed from the array `x`: under vmap it is batched wherever `x` is.

    A scan whose carry starts unbatched in an entry that its body makes batched is batched
    twice by vmap (JAX batches the body again with that entry batched), and a scan inside it
    twice per outer pass: exact mode's rollout traced in 28 s instead of 14 (docs/engine.md,
    "Tracing"). Carries start batched with this: `signbit(v) & ~signbit(v)` is False for every
    value, NaN included."""
    v = jnp.ravel(x)[0]
    return jnp.signbit(v) & ~jnp.signbit(v)


def batched_like(tree, no):
    """`tree` with every array leaf passed through `where(no, leaf, leaf)` (the same bits) so
    that it is batched wherever the False `no` (`false_like`) is."""
    return jax.tree.map(lambda a: jnp.where(no, a, a), tree)
