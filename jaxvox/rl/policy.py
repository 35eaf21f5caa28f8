"""Padded, masked actor-critic of the paper (docs/codesign.md §3.2), one fixed layout per task.

    layout = policy.body_layout(env, body)               # host side, once per body (NumPy)
    net = policy.ActorCritic()                           # static: hidden size, gains
    variables = policy.init_params(net, key, layout)     # padded params, body-correct init
    x = policy.obs_to_slots(obs, layout)                 # env's padded obs -> policy input slots
    mean, log_std, value = net.apply(variables, x, layout)
    env_action = policy.slots_to_action(a_cells, layout)  # grid-cell slots -> env action order

Slots (identical for every body of a task, so bodies stack into one batch):

* inputs: `[head | x of slot 0..S-1 | y of slot 0..S-1 | tail]` with one slot per possible
  sensor point (r, c, k) of a 5x5 body (`point_slot`: the 36 grid vertices with k = 0, then
  the 16 interior vertices with k = 1; S = 52, the env's robot point capacity);
* outputs: one action slot per grid cell, `r * 5 + c` (25).

Absent sensor slots are zeroed before the first layer (their kernel rows get exactly zero
gradient and change nothing); absent actuators are masked out of log-prob and entropy by
`ppo_core.masked_gaussian_*`. Initialisation is the one an *unpadded* network of the body
would get (ikostrikov's `MLPBase` + `DiagGaussian`): every orthogonal matrix is
drawn at the body's true (fan_in, fan_out) with flax's `orthogonal` initializer and scattered
into the body's slots; everything else in the padded kernels is 0. The padded `init_params`
therefore equals `flax.linen.Dense(kernel_init=orthogonal(gain))` layers of the unpadded
size, for the same key, up to QR rounding (tests/rl/test_ppo.py checks it).

The env's own padded obs puts the points in evogym's creation order (real ones first);
`body_layout` builds, per body, the host-side index tables that move them to (r, c, k) slots.
"""
from __future__ import annotations

import math
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

import sim.shard
from jaxvox.rl import ppo_core
from sim.constants import ROBOT_SIZE

GRID = ROBOT_SIZE                   # the robot's bounding box (rows, columns)
N_VERTEX = (GRID[0] + 1) * (GRID[1] + 1)
N_POINT_SLOTS = N_VERTEX + (GRID[0] - 1) * (GRID[1] - 1)   # 52: k = 1 only at interior vertices
N_ACTION_SLOTS = GRID[0] * GRID[1]                         # 25: one per grid cell

# ActorCritic's layer names (ikostrikov's `actor.0` etc.); inheritance addresses leaves by them
ACTOR_IN, ACTOR_HIDDEN, CRITIC_IN, CRITIC_HIDDEN = "actor_0", "actor_2", "critic_0", "critic_2"
VALUE_HEAD, MEAN_HEAD, LOG_STD = "critic_linear", "fc_mean", "log_std"


# ---------------------------------------------------------------------------------------------
# Host side: point bookkeeping (docs/codesign.md §3.1) and per-body index tables
# ---------------------------------------------------------------------------------------------


def point_keys(body) -> list[tuple[int, int, int]]:
    """(r, c, k) of every simulator point of `body`, in evogym's point order (docs/codesign.md §3.1)."""
    b = np.asarray(body)
    h, w = b.shape
    full = lambda r, c: 0 <= r < h and 0 <= c < w and b[r, c] != 0
    keys, seen = [], {}
    for r in range(h):
        for c in range(w):
            if b[r, c] == 0:
                continue
            corners = (
                ((r, c), not (full(r - 1, c) or full(r, c - 1))),
                ((r, c + 1), not (full(r - 1, c) or (full(r, c + 1) and full(r - 1, c + 1)))),
                ((r + 1, c), not full(r, c - 1)),
                ((r + 1, c + 1), True),
            )
            for (pr, pc), new in corners:
                if new:
                    k = seen.get((pr, pc), 0)
                    seen[(pr, pc)] = k + 1
                    keys.append((pr, pc, k))
    return keys


def point_slot(r: int, c: int, k: int) -> int:
    """Fixed input slot of sensor point (r, c, k): vertices (k = 0) row-major, then the
    interior vertices' second points (k = 1) row-major."""
    if k == 0:
        return r * (GRID[1] + 1) + c
    if k == 1 and 1 <= r < GRID[0] and 1 <= c < GRID[1]:
        return N_VERTEX + (r - 1) * (GRID[1] - 1) + (c - 1)
    raise ValueError(f"no slot for point {(r, c, k)}")


def actuator_cells(body) -> list[tuple[int, int]]:
    """(r, c) of each actuator voxel (codes 3, 4) in evogym's action order (row-major)."""
    b = np.asarray(body)
    return [(int(r), int(c)) for r, c in zip(*np.nonzero((b == 3) | (b == 4)))]


@struct.dataclass
class Layout:
    """Per-body index tables between the env's padded vectors and the policy's slots.

    I = head + 2 * 52 + tail policy inputs (= the env's obs_size), A = 25 action slots.
    """
    obs_src: jax.Array     # (I,) int32 env obs index feeding each input slot (0 when absent)
    in_mask: jax.Array     # (I,) bool input slot present in this body
    in_order: jax.Array    # (I,) int32 input slot of evogym's obs entry u (u < n_in), else I
    n_in: jax.Array        # () int32 evogym obs length of the body (head + 2 n + tail)
    act_cell: jax.Array    # (A,) int32 grid cell of evogym actuator j (j < n_act), else A
    out_mask: jax.Array    # (A,) bool grid cell holds an actuator
    n_act: jax.Array       # () int32 number of actuators


def body_layout(env, body) -> Layout:
    """Index tables of `body` for the task of `env` (host side, NumPy)."""
    b = np.asarray(body)
    if b.shape[0] > GRID[0] or b.shape[1] > GRID[1]:
        raise ValueError(f"body larger than {GRID}: {b.shape}")
    head, tail = env.task.head, env.task.tail
    R = env.robot_point_capacity
    if R != N_POINT_SLOTS or env.action_size != N_ACTION_SLOTS:
        raise ValueError("policy slots assume a 5x5 robot box")
    I = head + 2 * R + tail
    keys = point_keys(b)
    n = len(keys)

    obs_src = np.zeros(I, np.int32)
    in_mask = np.zeros(I, bool)
    in_order = np.full(I, I, np.int32)
    obs_src[:head] = np.arange(head)
    in_mask[:head] = True
    in_order[:head] = np.arange(head)
    for p, key in enumerate(keys):
        s = point_slot(*key)
        for part in (0, 1):                        # x's, then y's
            slot = head + part * R + s
            u = head + part * n + p                # evogym's (unpadded) index
            obs_src[slot] = head + part * R + p    # the env pads its points after the real ones
            in_mask[slot] = True
            in_order[u] = slot
    for t in range(tail):
        obs_src[head + 2 * R + t] = head + 2 * R + t
        in_mask[head + 2 * R + t] = True
        in_order[head + 2 * n + t] = head + 2 * R + t

    cells = actuator_cells(b)
    A = N_ACTION_SLOTS
    act_cell = np.full(A, A, np.int32)
    out_mask = np.zeros(A, bool)
    for j, (r, c) in enumerate(cells):
        act_cell[j] = r * GRID[1] + c
        out_mask[r * GRID[1] + c] = True
    return Layout(obs_src=jnp.asarray(obs_src), in_mask=jnp.asarray(in_mask),
                  in_order=jnp.asarray(in_order), n_in=jnp.asarray(head + 2 * n + tail, jnp.int32),
                  act_cell=jnp.asarray(act_cell), out_mask=jnp.asarray(out_mask),
                  n_act=jnp.asarray(len(cells), jnp.int32))


def stack_layouts(layouts) -> Layout:
    return jax.tree.map(lambda *x: sim.shard.stack_rows(x), *layouts)


def obs_to_slots(obs: jax.Array, layout: Layout) -> jax.Array:
    """(..., obs_size) env obs -> (..., I) policy input slots; absent slots exactly 0."""
    x = jnp.take(obs, layout.obs_src, axis=-1)
    return jnp.where(layout.in_mask, x, jnp.zeros((), x.dtype))


def slots_to_action(a: jax.Array, layout: Layout) -> jax.Array:
    """(..., 25) grid-cell action slots -> (..., 25) env action (evogym order first, padding 1).

    Padding entries are ignored by the env; 1.0 is the neutral actuation."""
    A = a.shape[-1]
    idx = jnp.minimum(layout.act_cell, A - 1)
    out = jnp.take(a, idx, axis=-1)
    return jnp.where(layout.act_cell < A, out, jnp.ones((), a.dtype))


def unpad_actions(a_cells, layout: Layout) -> np.ndarray:
    """(..., 25) cell slots -> (..., n_act) evogym-order action (host side)."""
    n = int(layout.n_act)
    return np.asarray(a_cells)[..., np.asarray(layout.act_cell)[:n]]


# ---------------------------------------------------------------------------------------------
# Body-correct orthogonal initialisation of padded kernels
# ---------------------------------------------------------------------------------------------


def _flat_normal(key, n_rows, n_cols, max_rows, max_cols, dtype):
    """`jax.random.normal(key, (n_rows, n_cols))` for runtime n_rows, n_cols, embedded at the
    top-left of a (max_rows, max_cols) zero matrix.

    With `jax_threefry_partitionable` (the default since JAX 0.5) element i of a normal draw
    depends only on the key and its flat index i, so the body's (n_rows, n_cols) draw is the
    prefix of one flat draw, re-indexed by i = r * n_cols + c.
    """
    flat = jax.random.normal(key, (max_rows * max_cols,), dtype)
    r = jnp.arange(max_rows)[:, None]
    c = jnp.arange(max_cols)[None, :]
    idx = jnp.clip(r * n_cols + c, 0, max_rows * max_cols - 1)
    keep = (r < n_rows) & (c < n_cols)
    return jnp.where(keep, flat[idx], jnp.zeros((), dtype))


def _qr_q(a):
    """`Q * sign(diag R)` of the reduced QR of a square matrix, as flax's orthogonal does it,
    by Householder reflections in plain JAX.

    (jaxlib's batched LAPACK geqrf deadlocked under `vmap` on the 2-core CPU here, so the QR is
    written out; it runs once per body at init.) The result is the unique Q with a positive R
    diagonal, i.e. LAPACK's up to rounding. Zero padding rows stay zero in Q's leading columns;
    trailing zero columns give zero Q columns (sign(0) = 0).
    """
    m, n = a.shape
    rows = jnp.arange(m)

    def reflect(k, carry):
        r, q = carry
        x = jnp.where(rows >= k, r[:, k], 0.0)
        alpha = x[k]
        s = jnp.where(alpha >= 0, 1.0, -1.0).astype(a.dtype)
        v = x.at[k].add(s * jnp.sqrt(jnp.sum(x * x)))
        vv = jnp.sum(v * v)
        beta = jnp.where(vv > 0, 2.0 / jnp.where(vv > 0, vv, 1.0), 0.0).astype(a.dtype)
        r = r - beta * jnp.outer(v, v @ r)
        q = q - beta * jnp.outer(q @ v, v)
        return r, q

    r, q = jax.lax.fori_loop(0, n, reflect, (a, jnp.eye(m, dtype=a.dtype)))
    return q[:, :n] * jnp.sign(jnp.diag(r))[None, :]


def orthogonal_padded(key, gain, n_in, n_out, max_in, max_out, dtype=jnp.float32):
    """(max_in, max_out) kernel whose top-left (n_in, n_out) block is exactly what
    `nn.initializers.orthogonal(gain)(key, (n_in, n_out))` returns; zeros elsewhere.

    n_in, n_out may be runtime values (<= max_in, max_out)."""
    # flax: if n_in < n_out it orthogonalises the transposed (n_out, n_in) draw
    m = max(max_in, max_out)
    # case tall: draw (n_in, n_out), Q is (n_in, n_out)
    a1 = _flat_normal(key, n_in, n_out, m, m, dtype)
    q1 = _qr_q(a1)
    # case wide: draw (n_out, n_in), Q is (n_out, n_in), kernel = Q.T
    a2 = _flat_normal(key, n_out, n_in, m, m, dtype)
    q2 = _qr_q(a2).T
    q = jnp.where(n_in < n_out, q2, q1)
    r = jnp.arange(m)[:, None]
    c = jnp.arange(m)[None, :]
    q = jnp.where((r < n_in) & (c < n_out), q, jnp.zeros((), dtype))
    return (gain * q[:max_in, :max_out]).astype(dtype)


def scatter_rows(k, order, n_slots):
    """Row u of k (unpadded order) -> row order[u] of an (n_slots, ...) zero array."""
    out = jnp.zeros((n_slots,) + k.shape[1:], k.dtype)
    return out.at[order].set(k[: order.shape[0]], mode="drop")


# ---------------------------------------------------------------------------------------------
# The network
# ---------------------------------------------------------------------------------------------


class SlotDense(nn.Module):
    """Dense layer over padded slots, initialised as the body's unpadded layer.

    `rows` / `cols` (optional): (max,) int slot of unpadded index u, out of range = absent,
    and `n_rows` / `n_cols` the body's true sizes; without them that side is dense.
    Parameter names and creation order (kernel, then bias) are `nn.Dense`'s, so the rngs
    are those an `nn.Dense` at the same place in the tree receives.
    """
    features: int
    gain: float

    @nn.compact
    def __call__(self, x, rows=None, n_rows=None, cols=None, n_cols=None):
        f_in = x.shape[-1]

        def init(key):
            ni = f_in if n_rows is None else n_rows
            no = self.features if n_cols is None else n_cols
            k = orthogonal_padded(key, self.gain, ni, no, f_in, self.features, jnp.float32)
            if rows is not None:
                k = scatter_rows(k, rows, f_in)
            if cols is not None:
                k = scatter_rows(k.T, cols, self.features).T
            return k

        kernel = self.param("kernel", init)
        bias = self.param("bias", nn.initializers.zeros_init(), (self.features,), jnp.float32)
        return jnp.dot(x.astype(kernel.dtype), kernel) + bias


class ActorCritic(nn.Module):
    """Separate actor / critic towers (64-64 tanh), Gaussian mean head, state-independent
    log-std (init 0), value head (docs/codesign.md §3.2; ikostrikov `MLPBase`: hidden layers and
    `critic_linear` orthogonal gain sqrt 2, `fc_mean` gain 1, zero biases).

    `__call__(x, layout)`: x (..., I) input slots (from `obs_to_slots`, then normalised) ->
    (mean (..., 25), log_std (25,), value (...)). Absent input slots are zeroed here too;
    absent action slots of `mean` / `log_std` are whatever their (never trained) parameters
    hold and must be masked with `layout.out_mask` (the ppo_core masked Gaussian does).
    """
    hidden: int = 64
    n_actions: int = N_ACTION_SLOTS
    hidden_gain: float = math.sqrt(2.0)
    mean_gain: float = 1.0
    value_gain: float = math.sqrt(2.0)

    @nn.compact
    def __call__(self, x, layout: Layout):
        x = jnp.where(layout.in_mask, x, jnp.zeros((), x.dtype)).astype(jnp.float32)
        rows = dict(rows=layout.in_order, n_rows=layout.n_in)
        h = jnp.tanh(SlotDense(self.hidden, self.hidden_gain, name=ACTOR_IN)(x, **rows))
        h = jnp.tanh(SlotDense(self.hidden, self.hidden_gain, name=ACTOR_HIDDEN)(h))
        g = jnp.tanh(SlotDense(self.hidden, self.hidden_gain, name=CRITIC_IN)(x, **rows))
        g = jnp.tanh(SlotDense(self.hidden, self.hidden_gain, name=CRITIC_HIDDEN)(g))
        value = SlotDense(1, self.value_gain, name=VALUE_HEAD)(g)[..., 0]
        mean = SlotDense(self.n_actions, self.mean_gain, name=MEAN_HEAD)(
            h, cols=layout.act_cell, n_cols=layout.n_act)
        log_std = self.param(LOG_STD, nn.initializers.zeros_init(), (self.n_actions,),
                             jnp.float32)
        return mean, log_std, value


def init_params(net: ActorCritic, key, layout: Layout) -> Any:
    """Fresh padded variables of `net` for one body (vmap over key, layout for a batch)."""
    x = jnp.zeros(layout.in_mask.shape, jnp.float32)
    return net.init(key, x, layout)


def log_prob(mean, log_std, action, layout: Layout):
    return ppo_core.masked_gaussian_logp(action, mean, log_std, layout.out_mask)


def entropy(log_std, layout: Layout):
    return ppo_core.masked_gaussian_entropy(log_std, layout.out_mask)
