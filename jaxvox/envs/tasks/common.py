"""Observation and reward building blocks of evogym's benchmark tasks (docs/physics.md §3.6, §5).

Every helper reproduces evogym's floating-point operations one for one, so that on a CPU
compiled with `sim.EXACT_COMPILER_OPTIONS` the results are bit-identical to evogym's:

* evogym hands positions to Python in voxel units, `p / 0.1` (`EvoSim`), and the benchmark
  envs multiply by 0.1 again; we divide by a *runtime* array of 0.1 (`Consts.tenth`), never by
  a literal, since XLA turns division by a constant into a reciprocal multiply (it does the
  same to a division by a broadcast array, so every divisor has the dividend's shape);
* numpy's `mean(axis=1)` over evogym's (2, n) column-major arrays sums sequentially from point
  0 to n-1 and then divides by n (`seq_mean`; n is a runtime array too);
* products that feed a sum go through `mul(a, b, zero)`: `zero` is a runtime int64 zero whose
  XOR hides the product from LLVM's FMA contraction (evogym never fuses); with `zero=None`
  `mul` is a plain product;
* the orientation (C++ `object_orientation_at_time`) follows Eigen 3.3.90's SSE2 reduction
  orders (`eigen_rowwise_sum`, `eigen_sum`) and truncates pi to 3.1415926; its `acos` is
  glibc's in exact mode (`glibc_acos`, a host callback) and XLA's otherwise (~1e-15 close).

Positions and velocities are the simulator's snapshot arrays in metres, (N, 2); the robot's
points are the block [0, R) with the real ones first, other objects sit at static offsets.
"""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from sim.exactmath import opaque

PI_TRUNC = 3.1415926          # evogym's C++ `double pi = 3.1415926`
VOXEL = 0.1                   # BenchmarkBase.VOXEL_SIZE
ORIENT_TINY = 0.0000001       # `object_orientation_at_time`'s degenerate-length test (metres^2)


@struct.dataclass
class Consts:
    """Runtime copies of the constants that appear as divisors (a body-independent pytree)."""
    tenth: jax.Array           # (N, 2) of 0.1: evogym's `/ VOXEL_SIZE` (float32 models, already
    #                            in voxels: 1.0, so `to_voxels` keeps them and `round_trip` gives metres)
    n_robot: jax.Array         # (2,) float64 number of real robot points (the mean's divisor)
    n_objects: jax.Array       # (K, 2) float64 point count of each non-robot object
    zero: jax.Array            # () int64 0, the FMA-contraction barrier of `mul` (see `opaque`)


def mul(a, b, zero=None) -> jax.Array:
    """`a * b` rounded on its own, never fused into a following add (with a runtime zero)."""
    return opaque(jnp.multiply(a, b), zero)


def seq_sum(x: jax.Array, n: jax.Array | int | None = None) -> jax.Array:
    """Sum over axis 0 in index order, `((x0 + x1) + x2) + ...`; rows >= n are skipped.

    numpy's reductions of evogym's arrays are sequential (docs/physics.md §5); `jnp.sum` is pairwise.
    """
    acc = x[0]
    for i in range(1, x.shape[0]):
        acc = acc + x[i] if n is None else jnp.where(i < n, acc + x[i], acc)
    return acc


def seq_mean(x: jax.Array, count: jax.Array, n=None) -> jax.Array:
    """numpy `mean` over points of (P, 2) `x`: sequential sum, then division by `count` (2,)."""
    return seq_sum(x, n) / count


def to_voxels(p: jax.Array, tenth: jax.Array) -> jax.Array:
    """`EvoSim` read-out: metres -> voxel units, `p / 0.1` (runtime divisor)."""
    return p / tenth


def round_trip(p: jax.Array, tenth: jax.Array, zero=None) -> jax.Array:
    """`BenchmarkBase.object_pos_at_time`: `(p / 0.1) * 0.1`, not always equal to `p`."""
    return mul(p / tenth, VOXEL, zero)


def vel_com(v_vox: jax.Array, count, n=None) -> jax.Array:
    """`get_vel_com_obs`: `mean(v / 0.1) * 0.1`, (2,)."""
    return seq_mean(v_vox, count, n) * VOXEL


def relative_pos(p_vox: jax.Array, count, n) -> jax.Array:
    """`get_relative_pos_obs` padded: `(P - mean(P)) * 0.1`, all x's (R,) then all y's (R,).

    Padding rows (index >= n) are zero.
    """
    m = seq_mean(p_vox, count, n)
    r = (p_vox - m[None, :]) * VOXEL
    keep = (jnp.arange(p_vox.shape[0]) < n)[:, None]
    r = jnp.where(keep, r, 0.0)
    return jnp.concatenate([r[:, 0], r[:, 1]])


def eigen_rowwise_sum(x: jax.Array, n) -> jax.Array:
    """Eigen `rowwise().sum()` of a (2, n) column-major matrix (packet-wise partial redux).

    `x` is (R, 2) (points first); the first n points count. Order per row:
    `p = x0; p += (x_i + x_i+1) + (x_i+2 + x_i+3)` for i = 1, 5, ... < size4 = (n-1) & ~3,
    then `p += x_i` one by one up to n-1.
    """
    R = x.shape[0]
    size4 = (n - 1) & ~3
    p = x[0]
    for i in range(1, R - 3, 4):
        blk = (x[i] + x[i + 1]) + (x[i + 2] + x[i + 3])
        p = jnp.where(i < size4, p + blk, p)
    for j in range(1, R):
        p = jnp.where((j > size4) & (j < n), p + x[j], p)
    return p


def eigen_sum(x: jax.Array, n) -> jax.Array:
    """Eigen `Array<double, 1, Dynamic>::sum()` with SSE2 packets of 2 (LinearVectorized redux).

    `x` is (R,), the first n (>= 1) entries count. Two packet accumulators over blocks of 4,
    combined, plus one more packet if n % 4 >= 2, horizontally added, then a scalar tail.
    """
    R = x.shape[0]
    aligned = n & ~1
    aligned2 = n & ~3
    a0, a1 = x[0], x[1]           # packet_res0
    b0, b1 = x[2], x[3]           # packet_res1
    for i in range(4, R - 3, 4):
        use = i < aligned2
        a0, a1 = jnp.where(use, a0 + x[i], a0), jnp.where(use, a1 + x[i + 1], a1)
        b0, b1 = jnp.where(use, b0 + x[i + 2], b0), jnp.where(use, b1 + x[i + 3], b1)
    wide = aligned > 2
    c0, c1 = a0 + b0, a1 + b1
    # one more packet at aligned2 when aligned > aligned2
    xa = x[jnp.minimum(aligned2, R - 2)]
    xb = x[jnp.minimum(aligned2 + 1, R - 1)]
    extra = aligned > aligned2
    c0, c1 = jnp.where(extra, c0 + xa, c0), jnp.where(extra, c1 + xb, c1)
    p0, p1 = jnp.where(wide, c0, a0), jnp.where(wide, c1, a1)
    res = p0 + p1
    res = jnp.where(n & 1, res + x[jnp.maximum(n - 1, 0)], res)
    return jnp.where(n < 2, x[0], res)


def _libm_acos(c):
    return np.vectorize(math.acos, otypes=[np.float64])(np.asarray(c, np.float64))


def glibc_acos(c: jax.Array) -> jax.Array:
    """The C library's `acos` (glibc's on Linux, as evogym's C++ calls it), through a host
    callback: exact mode's orientation. Python's `math.acos` is that function."""
    return jax.pure_callback(_libm_acos, jax.ShapeDtypeStruct(c.shape, c.dtype), c,
                             vmap_method="expand_dims")


def orientation(p_now: jax.Array, p_init: jax.Array, count, n, zero=None,
                acos=jnp.arccos, tiny: float = ORIENT_TINY) -> jax.Array:
    """C++ `object_orientation_at_time` (docs/physics.md §5) of the first n points of (R, 2) arrays;
    `count` is (2,) float n (a runtime divisor). `acos`: XLA's (default, ~1 ulp from glibc) or
    `glibc_acos` (bit-identical to evogym). `tiny`: the degenerate-length threshold in the
    positions' unit squared (evogym's 1e-7 m^2; x100 for voxels)."""
    cn = eigen_rowwise_sum(p_now, n) / count
    co = eigen_rowwise_sum(p_init, n) / count
    dn = p_now - cn[None, :]
    do = p_init - co[None, :]
    m = lambda a, b: mul(a, b, zero)
    mn = jnp.sqrt(m(dn[:, 0], dn[:, 0]) + m(dn[:, 1], dn[:, 1]))
    mo = jnp.sqrt(m(do[:, 0], do[:, 0]) + m(do[:, 1], do[:, 1]))
    # column by column: XLA rewrites a division by a broadcast into a reciprocal multiply
    un = jnp.stack([dn[:, 0] / mn, dn[:, 1] / mn], axis=-1)
    uo = jnp.stack([do[:, 0] / mo, do[:, 1] / mo], axis=-1)
    c = m(un[:, 0], uo[:, 0]) + m(un[:, 1], uo[:, 1])
    c = jnp.where(mn * mo < tiny, 0.99999, c)
    c = jnp.where(c > 1.0, 0.99999, c)
    c = jnp.where(c < -1.0, -0.99999, c)
    real = jnp.arange(p_now.shape[0]) < n
    c = jnp.where(real, c, 0.0)            # keep padding finite
    ang = m(acos(c), mo)
    theta = eigen_sum(jnp.where(real, ang, 0.0), n) / eigen_sum(jnp.where(real, mo, 0.0), n)
    cross = m(un[:, 0], uo[:, 1]) - m(un[:, 1], uo[:, 0])
    X = eigen_sum(jnp.where(real, cross, 0.0), n)
    return jnp.where(X > 0, 2 * PI_TRUNC - theta, theta)


def floor_obs(robot_vox: jax.Array, count, n, terrain_vox: jax.Array,
              sight_dist: int = 5, sight_range: float = 5) -> jax.Array:
    """`get_floor_obs(robot, terrain, sight_dist, sight_range)` times 0.1: (2 sd + 1,)."""
    c = seq_mean(robot_vox, count, n)
    tx, ty = terrain_vox[:, 0], terrain_vox[:, 1]
    keep = (tx > c[0] - (sight_dist + 0.5)) & (tx < c[0] + (sight_dist + 0.5)) & (ty < c[1])
    out = []
    for i in range(-sight_dist, sight_dist + 1):
        sel = keep & (tx > c[0] + (i - 0.5)) & (tx < c[0] + (i + 0.5))
        hi = jnp.max(jnp.where(sel, ty, -jnp.inf))
        default = (0.0 - sight_range) + c[1]       # np.zeros(..) - sight_range + com_y
        out.append(jnp.where(jnp.any(sel), hi, default))
    e = jnp.stack(out)
    return jnp.clip(c[1] - e, 0, sight_range) * VOXEL


def ceil_obs(robot_vox: jax.Array, count, n, terrain_vox: jax.Array,
             sight_dist: int = 5, sight_range: float = 5) -> jax.Array:
    """`get_ceil_obs(robot, terrain, sight_dist, sight_range)` times 0.1: (2 sd + 1,).

    The mirror of `floor_obs`: terrain points above the centre, the lowest per column,
    `clip(e - c.y, 0, sr)`; a column without any point reads `(0 + sr) + c.y`.
    """
    c = seq_mean(robot_vox, count, n)
    tx, ty = terrain_vox[:, 0], terrain_vox[:, 1]
    keep = (tx > c[0] - (sight_dist + 0.5)) & (tx < c[0] + (sight_dist + 0.5)) & (ty > c[1])
    out = []
    for i in range(-sight_dist, sight_dist + 1):
        sel = keep & (tx > c[0] + (i - 0.5)) & (tx < c[0] + (i + 0.5))
        lo = jnp.min(jnp.where(sel, ty, jnp.inf))
        default = (0.0 + sight_range) + c[1]
        out.append(jnp.where(jnp.any(sel), lo, default))
    e = jnp.stack(out)
    return jnp.clip(e - c[1], 0, sight_range) * VOXEL
