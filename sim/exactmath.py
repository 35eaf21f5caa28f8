"""glibc-identical double tanh for exact mode (docs/physics.md §6), in plain jnp.

XLA's tanh differs from glibc's in the last bits for about half of all inputs, and contact
friction evaluates tanh constantly. glibc 2.36 on x86-64 computes tanh through fdlibm's
algorithm with an expm1 compiled with FMA contraction (its polynomial evaluations are fused
multiply-adds: checked here against `math.tanh`). This module evaluates the same algorithm with
an exactly rounded FMA emulated from error-free transformations (Dekker's product, Knuth's sum
and Boldo-Melquiond's round-to-odd), which is only correct without FMA contraction by XLA, i.e.
under `EXACT_COMPILER_OPTIONS`. The constants are the fdlibm ones (public domain algorithm).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax
from jax.extend import core as jcore


def _hi(x):
    return (lax.bitcast_convert_type(x, jnp.uint64) >> 32).astype(jnp.uint32)


def _with_hi(x, hi):
    bits = lax.bitcast_convert_type(x, jnp.uint64) & jnp.uint64(0xFFFFFFFF)
    return lax.bitcast_convert_type(bits | (hi.astype(jnp.uint64) << 32), jnp.float64)


def _two_sum(a, b):
    s = a + b
    bb = s - a
    return s, (a - (s - bb)) + (b - bb)


def _two_prod(a, b, splitter):
    p = a * b
    ca, cb = splitter * a, splitter * b
    ah = ca - (ca - a)
    bh = cb - (cb - b)
    al, bl = a - ah, b - bh
    return p, (((ah * bh - p) + ah * bl) + al * bh) + al * bl


def _add_round_to_odd(x, y):
    s, err = _two_sum(x, y)
    bits = lax.bitcast_convert_type(s, jnp.int64)
    even = (bits & 1) == 0
    away = (err > 0) == (s > 0)
    bumped = lax.bitcast_convert_type(bits + jnp.where(away, 1, -1), jnp.float64)
    return jnp.where((err != 0) & even, bumped, s)


def fma(a, b, c, splitter):
    """a*b + c with a single rounding (no overflow/underflow assumed)."""
    uh, ul = _two_prod(a, b, splitter)
    th, tl = _two_sum(c, uh)
    return th + _add_round_to_odd(tl, ul)


# every constant reaches XLA as a runtime value: literals let its simplifier rewrite the
# error-free transformations (checked: a literal multiplicand breaks the emulated FMA)
CONSTANT_NAMES = ("ln2_hi", "ln2_lo", "invln2", "q1", "q2", "q3", "q4", "q5",
                  "half", "one", "two", "three", "six", "quarter", "splitter")
CONSTANT_VALUES = (6.93147180369123816490e-01, 1.90821492927058770002e-10,
                   1.44269504088896338700e+00, -3.33333333333331316428e-02,
                   1.58730158725481460165e-03, -7.93650757867487942473e-05,
                   4.00821782732936239552e-06, -2.01099218183624371326e-07,
                   0.5, 1.0, 2.0, 3.0, 6.0, 0.25, 134217729.0)


def _expm1(x, K):
    """fdlibm expm1 for the arguments tanh passes (|x| < 44), FMAs where glibc has them."""
    f = lambda a, b, c: fma(a, b, c, K["splitter"])
    hx = _hi(x) & jnp.uint32(0x7FFFFFFF)
    neg = x < 0
    reduce_ = hx > jnp.uint32(0x3FD62E42)                     # |x| > 0.5 ln2
    near = hx < jnp.uint32(0x3FF0A2B2)                        # |x| < 1.5 ln2
    kk = (K["invln2"] * x + jnp.where(neg, -K["half"], K["half"])).astype(jnp.int32)  # C cast
    k = jnp.where(reduce_, jnp.where(near, jnp.where(neg, -1, 1), kk), 0)
    t = k.astype(jnp.float64)
    hi = jnp.where(near, jnp.where(neg, x + K["ln2_hi"], x - K["ln2_hi"]), x - t * K["ln2_hi"])
    lo = jnp.where(near, jnp.where(neg, -K["ln2_lo"], K["ln2_lo"]), t * K["ln2_lo"])
    xr = jnp.where(reduce_, hi - lo, x)
    c = jnp.where(reduce_, (hi - xr) - lo, 0.0)
    x = xr
    hfx = K["half"] * x
    hxs = x * hfx
    R1 = f(hxs, K["q1"], K["one"])
    h2 = hxs * hxs
    R2 = f(hxs, K["q3"], K["q2"])
    h4 = h2 * h2
    R3 = f(hxs, K["q5"], K["q4"])
    r1 = f(h4, R3, f(h2, R2, R1))
    t = f(-r1, hfx, K["three"])
    e = hxs * ((r1 - t) / f(-x, t, K["six"]))
    out_k0 = x - f(x, e, -hxs)
    e = f(x, e - c, -c) - hxs
    out_km1 = K["half"] * (x - e) - K["half"]
    out_k1 = jnp.where(x < -K["quarter"], -K["two"] * (e - (x + K["half"])),
                       K["one"] + K["two"] * (x - e))
    ku = k.astype(jnp.uint32)
    one = jnp.broadcast_to(K["one"], x.shape)
    y = K["one"] - (e - x)
    out_far = _with_hi(y, _hi(y) + (ku << 20)) - K["one"]
    t1 = _with_hi(one, jnp.uint32(0x3FF00000) - (jnp.uint32(0x200000) >> jnp.clip(k, 0, 31).astype(jnp.uint32)))
    y1 = t1 - (e - x)
    out_mid = _with_hi(y1, _hi(y1) + (ku << 20))
    t2 = _with_hi(one * 0.0, (jnp.uint32(0x3FF) - jnp.clip(k, 0, 1023).astype(jnp.uint32)) << 20)
    y2 = (x - (e + t2)) + K["one"]
    out_high = _with_hi(y2, _hi(y2) + (ku << 20))
    out = jnp.where(k < 20, out_mid, out_high)
    out = jnp.where((k <= -2) | (k > 56), out_far, out)
    out = jnp.where(k == 1, out_k1, out)
    out = jnp.where(k == -1, out_km1, out)
    return jnp.where(k == 0, out_k0, out)


def glibc_tanh(x: jax.Array, consts: jax.Array) -> jax.Array:
    """tanh(x) bit-identical to glibc's on x86-64 (exact mode only). `consts` is the runtime
    vector `CONSTANT_VALUES` (e.g. `Model.mesh.exact_consts`)."""
    K = {n: consts[i] for i, n in enumerate(CONSTANT_NAMES)}
    ix = _hi(x) & jnp.uint32(0x7FFFFFFF)
    ax = jnp.abs(x)
    ge1 = ix >= jnp.uint32(0x3FF00000)
    arg = jnp.where(ge1, K["two"] * ax, -K["two"] * ax)
    arg = jnp.where(ix >= jnp.uint32(0x40360000), 0.0, arg)  # keep the unused lanes tame
    t = _expm1(arg, K)
    z = jnp.where(ge1, K["one"] - K["two"] / (t + K["two"]), -t / (t + K["two"]))
    z = jnp.where(ix < jnp.uint32(0x3C800000), ax * (K["one"] + ax), z)
    z = jnp.where(ix >= jnp.uint32(0x40360000), K["one"], z)
    z = jnp.where(ax == 0, ax, z)
    return jnp.where(jnp.isnan(x), x, jnp.where(x < 0, -z, z))


# ------------------------------------------------------------------------------------------
# No FMA contraction without `xla_backend_optimization_level=0`.
#
# LLVM (XLA CPU always sets AllowFPOpFusion=Fast) contracts a product whose only use is an add
# or subtract into an FMA, and XLA's fusion emitters do so even at optimisation level 0: that
# was the last-bit change seen with "fusion" enabled (checked: with FMA removed from the ISA,
# `xla_cpu_max_isa=AVX`, every option set is bit-exact). `no_contraction` re-traces a function
# with every floating-point product passed through an opaque identity (bitcast to integer,
# xor with a zero that is only known at run time, bitcast back), so no add ever sees a
# multiply and the default optimisation level with fusion stays IEEE-exact.

_OPAQUE_INT = {jnp.dtype(jnp.float64): jnp.int64, jnp.dtype(jnp.float32): jnp.int32}


def runtime_zero(consts: jax.Array) -> jax.Array:
    """() int64 zero computed from the runtime vector `CONSTANT_VALUES` (its `one`), so that
    neither XLA nor LLVM can fold it, as long as `consts` is a traced argument."""
    one = lax.bitcast_convert_type(consts[CONSTANT_NAMES.index("one")], jnp.int64)
    return one ^ jnp.int64(0x3FF0000000000000)


def opaque(x, zero):
    """`x` unchanged but opaque to the compiler: its bits XOR a runtime zero (None: no-op)."""
    if zero is None:
        return x
    it = _OPAQUE_INT.get(jnp.dtype(x.dtype))
    if it is None:
        return x
    z = zero.astype(it)
    return lax.bitcast_convert_type(lax.bitcast_convert_type(x, it) ^ z, x.dtype)


_PRODUCTS = ("mul", "square", "integer_pow", "dot_general")
_INLINE = ("jit", "pjit", "closed_call", "core_call", "remat", "checkpoint",
           "custom_jvp_call", "custom_vjp_call", "custom_vjp_call_jaxpr")


def _SAFE_SCATTER(name):
    # scatters carry their combiner as a jaxpr; only a product combiner would matter
    return name.startswith("scatter") and "mul" not in name


def _inline_jaxpr(params):
    for k in ("jaxpr", "call_jaxpr", "fun_jaxpr"):
        j = params.get(k)
        if j is not None:
            return (j.jaxpr, j.consts) if hasattr(j, "consts") else (j, ())
    raise NotImplementedError(f"no sub-jaxpr in {sorted(params)}")


def _eval(jaxpr, consts, args, zero):
    env = {}

    def read(v):
        return v.val if isinstance(v, jcore.Literal) else env[v]

    for v, x in zip(jaxpr.constvars, consts):
        env[v] = x
    for v, x in zip(jaxpr.invars, args):
        env[v] = x
    for e in jaxpr.eqns:
        ins = [read(v) for v in e.invars]
        name, p = e.primitive.name, e.params
        if name in _INLINE:
            j, c = _inline_jaxpr(p)
            outs = _eval(j, c, ins, zero)
        elif name == "scan":
            nc, nk, body = p["num_consts"], p["num_carry"], p["jaxpr"]
            cs, init, xs = ins[:nc], ins[nc:nc + nk], ins[nc + nk:]

            def f(carry, x, body=body, cs=cs, nk=nk):
                o = _eval(body.jaxpr, body.consts, [*cs, *carry, *x], zero)
                return o[:nk], o[nk:]

            carry, ys = lax.scan(f, init, xs, length=p["length"], reverse=p["reverse"],
                                 unroll=p["unroll"])
            outs = [*carry, *ys]
        elif name == "while":
            cn, bn = p["cond_nconsts"], p["body_nconsts"]
            cj, bj = p["cond_jaxpr"], p["body_jaxpr"]
            cc, bc, init = ins[:cn], ins[cn:cn + bn], ins[cn + bn:]
            outs = lax.while_loop(
                lambda c, cj=cj, cc=cc: _eval(cj.jaxpr, cj.consts, [*cc, *c], zero)[0],
                lambda c, bj=bj, bc=bc: _eval(bj.jaxpr, bj.consts, [*bc, *c], zero), init)
        elif name == "cond":
            fns = [lambda *o, br=br: _eval(br.jaxpr, br.consts, list(o), zero)
                   for br in p["branches"]]
            outs = lax.switch(ins[0], fns, *ins[1:])
        else:
            if (name not in _PRODUCTS and not _SAFE_SCATTER(name)
                    and list(jcore.jaxprs_in_params(p))):
                raise NotImplementedError(f"no_contraction: primitive {name} with sub-jaxprs")
            outs = e.primitive.bind(*ins, **p)
            if not e.primitive.multiple_results:
                outs = [outs]
            if name in _PRODUCTS:
                outs = [opaque(o, zero) for o in outs]
        for v, x in zip(e.outvars, outs):
            if not isinstance(v, jcore.DropVar):
                env[v] = x
    return [read(v) for v in jaxpr.outvars]


def no_contraction(fn, zero_of):
    """`fn` with every floating-point product made opaque to FMA contraction (see above).

    `zero_of(*args)` gives the runtime zero (e.g. `runtime_zero(model.mesh.exact_consts)`)."""
    def wrapped(*args):
        closed, shape = jax.make_jaxpr(fn, return_shape=True)(*args)
        leaves = jax.tree.leaves(args)
        outs = _eval(closed.jaxpr, closed.consts, leaves, zero_of(*args))
        return jax.tree.unflatten(jax.tree.structure(shape), outs)
    return wrapped
