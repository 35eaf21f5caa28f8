"""Lamarckian controller inheritance (jaxvox.codesign.inherit, docs/codesign.md §3.3-§3.4).

Parent "trained" params are random normal values in every slot the parent body has (zeros
elsewhere, as training leaves them), so each copied entry can be traced back to the one parent
entry it equals.
"""
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxvox
from jaxvox.codesign import inherit
from jaxvox.codesign import structure
from jaxvox.rl import policy as pol
from jaxvox.rl import ppo_core as core

WALK = "Walker-v0"
S, A = pol.N_POINT_SLOTS, pol.N_ACTION_SLOTS
NET = pol.ActorCritic()
WALKER_BODY = np.array([[3, 3, 3, 3, 3], [3, 3, 3, 3, 3], [3, 3, 0, 3, 3], [3, 3, 0, 3, 3],
                        [3, 3, 0, 3, 3]])
NO_CUT = [-1, -1]


@functools.lru_cache(maxsize=None)
def env_of(task):
    return jaxvox.make(task)


def layout(task, body):
    return pol.body_layout(env_of(task), np.asarray(body))


_SHAPES = {}


def param_shapes(task):
    """Param shapes of `task` (they depend on its input size only)."""
    n = inherit.input_size(task)
    if n not in _SHAPES:
        lay = layout(task, WALKER_BODY)
        _SHAPES[n] = jax.eval_shape(lambda k: pol.init_params(NET, k, lay), jax.random.key(0))
    return _SHAPES[n]


def trained_like(seed, task, body):
    """Random params of `body` with the padded zeros a trained network keeps."""
    lay = layout(task, body)
    rng = np.random.default_rng(seed)
    tree = jax.tree.map(lambda s: rng.normal(size=s.shape).astype(np.float32),
                        param_shapes(task))
    p = tree["params"]
    inm, outm = np.asarray(lay.in_mask), np.asarray(lay.out_mask)
    for name in ("actor_0", "critic_0"):
        p[name]["kernel"] *= inm[:, None]
    p["fc_mean"]["kernel"] *= outm[None, :]
    p["fc_mean"]["bias"] *= outm
    p["log_std"] *= outm
    return tree


def stack(trees):
    return jax.tree.map(lambda *x: np.stack(x), *trees)


def at(tree, i):
    return jax.tree.map(lambda x: np.asarray(x[i]), tree)


def P(tree):
    return tree["params"]


apply_jit = jax.jit(inherit.apply)


@functools.lru_cache(maxsize=None)
def net_apply(task):
    return jax.jit(lambda params, x, lay: NET.apply(params, x, lay))


def inherit_mutation(task, parent, child, seed=0, options=inherit.InheritOptions()):
    pp = trained_like(100 + seed, task, parent)
    fp = trained_like(200 + seed, task, child)
    tab = inherit.build_tables(task, np.asarray(child)[None], np.asarray(parent)[None],
                               [[0, -1]], [NO_CUT], np.random.default_rng(seed), options=options)
    out = apply_jit(tab, stack([pp]), stack([fp]))
    return pp, fp, at(out, 0), tab


def row_of(key):
    return pol.point_slot(*key)


# ---------------------------------------------------------------------------------------------
# mutation (docs/codesign.md §3.3)
# ---------------------------------------------------------------------------------------------

FIG4_PARENT = np.zeros((5, 5), int)
FIG4_PARENT[4, :2] = [3, 3]
FIG4_CHILD = np.zeros((5, 5), int)
FIG4_CHILD[4, 1:3] = [3, 4]


def test_figure4_case_by_hand():
    """Parent: actuators at cells (4,0), (4,1). Child: lost (4,0) (with the points (4,0),
    (5,0): "Sensor1"/"Actuator2"), gained (4,2) (points (4,3), (5,3): "Sensor3"/"Actuator3")."""
    head = 2                                        # Walker-v0: COM velocity x, y
    lay_c = layout(WALK, FIG4_CHILD)
    fresh = jax.jit(lambda k: pol.init_params(NET, k, lay_c))(jax.random.key(7))
    fresh = jax.tree.map(np.asarray, fresh)
    pp = trained_like(1, WALK, FIG4_PARENT)
    tab = inherit.build_tables(WALK, FIG4_CHILD[None], FIG4_PARENT[None], [[0, -1]], [NO_CUT],
                               np.random.default_rng(0))
    cp = at(apply_jit(tab, stack([pp]), stack([fresh])), 0)
    # point slots r * 6 + c (k = 0), worked out by hand
    shared = [4 * 6 + 1, 4 * 6 + 2, 5 * 6 + 1, 5 * 6 + 2]
    new = [4 * 6 + 3, 5 * 6 + 3]
    copied_rows = [0, 1] + [head + s for s in shared] + [head + S + s for s in shared]
    new_rows = [head + s for s in new] + [head + S + s for s in new]
    for name in ("actor_0", "critic_0"):
        k_child, k_par, k_fresh = (P(t)[name]["kernel"] for t in (cp, pp, fresh))
        for r in range(k_child.shape[0]):
            want = k_par[r] if r in copied_rows else k_fresh[r]
            np.testing.assert_array_equal(k_child[r], want, err_msg=f"{name} row {r}")
        assert np.all(np.abs(k_fresh[new_rows]).sum(axis=1) > 0)   # Sensor3: fresh orthogonal
        assert np.all(k_par[[head + 24, head + 30]] != 0)          # Sensor1 existed ...
        assert np.all(k_child[[head + 24, head + 30]] == 0)         # ... and is dropped
    kept, gained, lost = 4 * 5 + 1, 4 * 5 + 2, 4 * 5 + 0
    for leaf in ("fc_mean/kernel", "fc_mean/bias", "log_std"):
        get = lambda t: np.asarray(functools.reduce(lambda d, k: d[k], leaf.split("/"), P(t)))
        c, p, f = get(cp)[..., :], get(pp), get(fresh)
        np.testing.assert_array_equal(c[..., kept], p[..., kept])          # Actuator1 copied
        np.testing.assert_array_equal(c[..., gained], f[..., gained])      # Actuator3 fresh
        assert np.all(c[..., lost] == 0) and np.all(p[..., lost] != 0)     # Actuator2 gone
    assert np.abs(P(fresh)["fc_mean"]["kernel"][:, gained]).sum() > 0
    for name in inherit.HIDDEN_LEAVES:                                     # copied whole
        a, b = name.split("/")
        np.testing.assert_array_equal(P(cp)[a][b], P(pp)[a][b])


def test_share_hv_option():
    child = FIG4_PARENT.copy()
    child[4, 1] = 4                                  # H actuator turned V
    for share, src in ((True, inherit.PARENT1), (False, inherit.FRESH)):
        pp, fp, cp, tab = inherit_mutation(WALK, FIG4_PARENT, child,
                                           options=inherit.InheritOptions(share_hv=share))
        assert tab.out_src[0, 21] == src and tab.out_src[0, 20] == inherit.PARENT1
        want = (pp if share else fp)["params"]["fc_mean"]["kernel"][:, 21]
        np.testing.assert_array_equal(P(cp)["fc_mean"]["kernel"][:, 21], want)


@pytest.mark.parametrize("body", [WALKER_BODY, FIG4_PARENT])
def test_identical_child_gets_identical_params_and_outputs(body):
    pp, _, cp, _ = inherit_mutation(WALK, body, body, seed=3)
    jax.tree.map(np.testing.assert_array_equal, cp, pp)
    lay = layout(WALK, body)
    x = np.random.default_rng(0).normal(size=(8, env_of(WALK).obs_size)).astype(np.float32)
    a, b = net_apply(WALK)(pp, x, lay), net_apply(WALK)(cp, x, lay)
    jax.tree.map(np.testing.assert_array_equal, a, b)


def test_mutation_child_matches_parent_on_shared_sensors():
    rng = np.random.default_rng(5)
    done = 0
    while done < 3:
        child = structure.mutate(rng, WALKER_BODY, {structure.body_hash(WALKER_BODY)}, rate=0.2)
        kp, kc = set(pol.point_keys(WALKER_BODY)), set(pol.point_keys(child))
        if kc <= kp or not kp - kc:                  # want both lost and new sensors
            continue
        done += 1
        pp, _, cp, _ = inherit_mutation(WALK, WALKER_BODY, child, seed=done)
        lay_p, lay_c = layout(WALK, WALKER_BODY), layout(WALK, child)
        x = rng.normal(size=(16, env_of(WALK).obs_size)).astype(np.float32)
        x *= np.asarray(lay_p.in_mask & lay_c.in_mask)     # new (and lost) sensors read 0
        mp, lp, vp = net_apply(WALK)(pp, x, lay_p)
        mc, lc, vc = net_apply(WALK)(cp, x, lay_c)
        np.testing.assert_allclose(vc, vp, rtol=1e-6, atol=1e-6)
        both = np.asarray(lay_p.out_mask & lay_c.out_mask)
        assert both.any()
        np.testing.assert_allclose(np.asarray(mc)[:, both], np.asarray(mp)[:, both], rtol=1e-6,
                                   atol=1e-6)
        np.testing.assert_array_equal(np.asarray(lc)[both], np.asarray(lp)[both])
        # and the new sensors do matter once they read something
        new = np.asarray(lay_c.in_mask & ~lay_p.in_mask)
        _, _, v2 = net_apply(WALK)(cp, x + new.astype(np.float32), lay_c)
        assert np.max(np.abs(np.asarray(v2) - np.asarray(vc))) > 1e-4


# corner contact: voxels (1,1) and (2,2) touch only at a corner (their shared neighbours (1,2)
# and (2,1) are empty), so grid vertex (2,2) holds two points, (2,2,0) and (2,2,1)
DUP_PARENT = np.array([[0, 0, 0, 0, 0], [3, 3, 0, 0, 0], [1, 0, 3, 0, 0], [1, 1, 1, 4, 1],
                       [0, 0, 0, 0, 0]])
NO_DUP = DUP_PARENT.copy()
NO_DUP[2, 1] = 1                                     # (2,1) joins them: one point at (2,2)


def test_duplicate_points_map_by_rck():
    assert {(2, 2, 0), (2, 2, 1)} <= set(pol.point_keys(DUP_PARENT))          # preconditions
    assert (2, 2, 1) not in pol.point_keys(NO_DUP)
    head = env_of(WALK).task.head
    kern = lambda t, name="actor_0": P(t)[name]["kernel"]
    # child keeps both points (a far voxel changed): each copies its own (r, c, k) row
    child = DUP_PARENT.copy()
    child[3, 4] = 0
    assert structure.is_valid(child)
    pp, fp, cp, _ = inherit_mutation(WALK, DUP_PARENT, child, seed=4)
    for part in (0, S):
        r0, r1 = (head + part + row_of((2, 2, k)) for k in (0, 1))
        np.testing.assert_array_equal(kern(cp)[[r0, r1]], kern(pp)[[r0, r1]])
        assert not np.array_equal(kern(cp)[r0], kern(cp)[r1])
    # child gains the second point: it is new (fresh), its k = 0 twin is copied
    pp, fp, cp, tab = inherit_mutation(WALK, NO_DUP, DUP_PARENT, seed=5)
    for part in (0, S):
        r0, r1 = (head + part + row_of((2, 2, k)) for k in (0, 1))
        np.testing.assert_array_equal(kern(cp, "critic_0")[r1], kern(fp, "critic_0")[r1])
        np.testing.assert_array_equal(kern(cp, "critic_0")[r0], kern(pp, "critic_0")[r0])
        assert tab.in_src[0, 1, r1] == inherit.FRESH
    # child loses it: the parent's k = 1 row is dropped, k = 0 copied
    pp, fp, cp, _ = inherit_mutation(WALK, DUP_PARENT, NO_DUP, seed=6)
    r0, r1 = (head + row_of((2, 2, k)) for k in (0, 1))
    np.testing.assert_array_equal(kern(cp)[r0], kern(pp)[r0])
    assert np.all(kern(cp)[r1] == 0) and np.all(kern(pp)[r1] != 0)


def _reference_mutation(task, parent, child, pp, fp):
    """Spec §3.3 on unpadded networks: index maps over evogym's input / action order."""
    t = env_of(task).task
    kp, kc = pol.point_keys(parent), pol.point_keys(child)
    np_, nc = len(kp), len(kc)
    lay_p, lay_c = layout(task, parent), layout(task, child)
    order_p = np.asarray(lay_p.in_order)[: t.head + 2 * np_ + t.tail]
    order_c = np.asarray(lay_c.in_order)[: t.head + 2 * nc + t.tail]
    in_map = {i: i for i in range(t.head)}
    for p, key in enumerate(kp):
        if key in kc:
            q = kc.index(key)
            in_map[t.head + p] = t.head + q
            in_map[t.head + np_ + p] = t.head + nc + q
    for j in range(t.tail):
        in_map[t.head + 2 * np_ + j] = t.head + 2 * nc + j
    ap, ac = pol.actuator_cells(parent), pol.actuator_cells(child)
    out_map = {i: ac.index(cell) for i, cell in enumerate(ap) if cell in ac}
    out = {}
    for name in ("actor_0", "critic_0"):
        w_par = P(pp)[name]["kernel"][order_p]            # (n_in parent, 64), evogym order
        w = P(fp)[name]["kernel"][order_c].copy()
        for u, v in in_map.items():
            w[v] = w_par[u]
        out[name] = w
    cols_p = [r * 5 + c for r, c in ap]
    cols_c = [r * 5 + c for r, c in ac]
    m_par, m = P(pp)["fc_mean"]["kernel"][:, cols_p], P(fp)["fc_mean"]["kernel"][:, cols_c].copy()
    for i, j in out_map.items():
        m[:, j] = m_par[:, i]
    out["fc_mean"] = m
    return out, order_c, cols_c


@pytest.mark.parametrize("task", jaxvox.tasks.TASK_NAMES)
def test_mutation_matches_unpadded_reference_and_heads_tails(task):
    """A mutation child (checked against the unpadded reference) and a crossover child (head
    and tail rows) of every task, Carrier-v0 and Pusher-v0 included: their 6 head inputs hold
    the box, and map to themselves, not onto points as the reference code has it."""
    rng = np.random.default_rng(sum(map(ord, task)))
    t = env_of(task).task
    ends = list(range(t.head)) + [t.head + 2 * S + j for j in range(t.tail)]
    parent = structure.sample_body(rng)
    mut = structure.mutate(rng, parent, {structure.body_hash(parent)}, rate=0.3)
    while True:
        a, b = structure.sample_body(rng), structure.sample_body(rng)
        axis, mid = int(rng.integers(2)), int(rng.integers(1, 5))
        cx = structure.crossover_at(a, b, axis, mid)
        if structure.is_valid(cx):
            break
    parents, kids = [parent, a, b], [mut, cx]
    pps = [trained_like(10 + j, task, x) for j, x in enumerate(parents)]
    fps = [trained_like(20 + j, task, x) for j, x in enumerate(kids)]
    tab = inherit.build_tables(task, np.stack(kids), np.stack(parents), [[0, -1], [1, 2]],
                               [NO_CUT, [axis, mid]], rng)
    out = apply_jit(tab, stack(pps), stack(fps))
    cm, cc = at(out, 0), at(out, 1)
    ref, order_c, cols_c = _reference_mutation(task, parent, mut, pps[0], fps[0])
    for name in ("actor_0", "critic_0"):
        k = P(cm)[name]["kernel"]
        np.testing.assert_array_equal(k[order_c], ref[name])
        np.testing.assert_array_equal(k[ends], P(pps[0])[name]["kernel"][ends])
        for j in ends:               # crossover: each head / tail row from one of its parents
            hit = [np.array_equal(P(cc)[name]["kernel"][j], P(q)[name]["kernel"][j])
                   for q in pps[1:]]
            assert sum(hit) == 1, (name, j)
    np.testing.assert_array_equal(P(cm)["fc_mean"]["kernel"][:, cols_c], ref["fc_mean"])
    if t.head == 6:                                   # the box inputs, by hand
        np.testing.assert_array_equal(P(cm)["actor_0"]["kernel"][2:6],
                                      P(pps[0])["actor_0"]["kernel"][2:6])


# ---------------------------------------------------------------------------------------------
# crossover (docs/codesign.md §3.4)
# ---------------------------------------------------------------------------------------------


def _crossover_generation(seed=0, per_cut=3):
    rng = np.random.default_rng(seed)
    kids, parents, pidx, cuts = [], [], [], []
    for axis in (0, 1):
        for mid in (1, 2, 3, 4):
            got = 0
            while got < per_cut:
                a, b = structure.sample_body(rng), structure.sample_body(rng)
                child = structure.crossover_at(a, b, axis, mid)
                if not structure.is_valid(child):
                    continue
                got += 1
                parents += [a, b]
                pidx.append([len(parents) - 2, len(parents) - 1])
                cuts.append([axis, mid])
                kids.append(child)
    return np.stack(kids), np.stack(parents), np.array(pidx), np.array(cuts)


@pytest.fixture(scope="module")
def crossover_case():
    kids, parents, pidx, cuts = _crossover_generation()
    pps = [trained_like(300 + i, WALK, b) for i, b in enumerate(parents)]
    fps = [trained_like(900 + i, WALK, b) for i, b in enumerate(kids)]
    tab = inherit.build_tables(WALK, kids, parents, pidx, cuts, np.random.default_rng(11))
    out = apply_jit(tab, stack(pps), stack(fps))
    return kids, parents, pidx, cuts, pps, out, tab


def test_crossover_every_slot_from_the_expected_parent(crossover_case):
    kids, parents, pidx, cuts, pps, out, _ = crossover_case
    head = env_of(WALK).task.head
    seen = {"only": 0, "tie": [0, 0], "fallback": 0, "tower_split": 0, "head": [0, 0]}
    for b, child in enumerate(kids):
        (i1, i2), (axis, mid) = pidx[b], cuts[b]
        par = (P(pps[i1]), P(pps[i2]))
        cp = P(at(out, b))
        pkeys = [set(pol.point_keys(parents[i])) for i in (i1, i2)]
        rows_of = {name: {part: {} for part in (0, S)} for name in ("actor_0", "critic_0")}
        for name in rows_of:                          # parent row bytes -> (parent, key)
            for part in (0, S):
                for s in (0, 1):
                    for key in pkeys[s]:
                        row = par[s][name]["kernel"][head + part + row_of(key)]
                        rows_of[name][part].setdefault(row.tobytes(), []).append((s, key))
        for (r, c, k) in pol.point_keys(child):
            coord = (r, c)[axis]
            has = [any(q[:2] == (r, c) for q in ks) for ks in pkeys]
            for part in (0, S):
                srcs = []
                for name in ("actor_0", "critic_0"):
                    row = cp[name]["kernel"][head + part + row_of((r, c, k))]
                    # which parent row does the child row equal?
                    hits = rows_of[name][part].get(row.tobytes(), [])
                    assert len(hits) == 1, (b, (r, c, k), hits)
                    s, key = hits[0]
                    assert key[:2] == (r, c)
                    assert key == ((r, c, k) if (r, c, k) in pkeys[s] else (r, c, 0))
                    seen["fallback"] += key != (r, c, k)
                    if coord < mid:
                        assert s == 0
                    elif coord > mid:
                        assert s == 1
                    elif has[0] and has[1]:
                        seen["tie"][s] += 1
                    else:
                        assert has[s]
                        seen["only"] += 1
                    srcs.append(s)
                seen["tower_split"] += srcs[0] != srcs[1]
        for j in range(head):                        # head: a random parent, same index
            for name in ("actor_0", "critic_0"):
                hit = [np.array_equal(cp[name]["kernel"][j], p[name]["kernel"][j]) for p in par]
                assert sum(hit) == 1
                seen["head"][hit.index(True)] += 1
        for (r, c) in pol.actuator_cells(child):      # actuators: the voxel's side
            s = 0 if (r, c)[axis] < mid else 1
            a = r * 5 + c
            np.testing.assert_array_equal(cp["fc_mean"]["kernel"][:, a],
                                          par[s]["fc_mean"]["kernel"][:, a])
            assert cp["fc_mean"]["bias"][a] == par[s]["fc_mean"]["bias"][a]
            assert cp["log_std"][a] == par[s]["log_std"][a]
    # the case mix this generation exercises
    assert seen["only"] > 0 and min(seen["tie"]) > 0 and seen["tower_split"] > 0
    assert min(seen["head"]) > 0
    assert seen["fallback"] > 0


def test_crossover_hidden_elements_half_half_and_reproducible(crossover_case):
    kids, parents, pidx, cuts, pps, out, tab = crossover_case
    fracs = []
    for b in range(len(kids)):
        i1, i2 = pidx[b]
        for name in inherit.HIDDEN_LEAVES:
            a, c = name.split("/")
            x, p1, p2 = P(at(out, b))[a][c], P(pps[i1])[a][c], P(pps[i2])[a][c]
            from1, from2 = x == p1, x == p2
            assert np.all(from1 | from2), name
            np.testing.assert_array_equal(from1, tab.hidden[name][b] == inherit.PARENT1)
            if name == "actor_2/kernel":
                fracs.append(from1.mean())
    fracs = np.array(fracs)
    assert np.all(np.abs(fracs - 0.5) < 0.05) and np.abs(fracs.mean() - 0.5) < 0.01
    assert np.std(fracs) > 0                          # independent draws per child
    # same generator seed, same tables; another seed, other tables
    again = inherit.build_tables(WALK, kids, parents, pidx, cuts, np.random.default_rng(11))
    other = inherit.build_tables(WALK, kids, parents, pidx, cuts, np.random.default_rng(12))
    jax.tree.map(np.testing.assert_array_equal, again, tab)
    assert not np.array_equal(other.hidden["actor_2/kernel"], tab.hidden["actor_2/kernel"])
    assert not np.array_equal(other.in_src, tab.in_src)


# ---------------------------------------------------------------------------------------------
# generation-level behaviour, options, validation
# ---------------------------------------------------------------------------------------------


def test_mixed_generation_one_trace_and_fresh_children():
    traces = []

    @jax.jit
    def f(tab, pp, fp):
        traces.append(1)
        return inherit.apply(tab, pp, fp)

    rng = np.random.default_rng(2)
    for gen in range(2):
        parents = [structure.sample_body(rng) for _ in range(2)]
        mut = structure.mutate(rng, parents[0], set())
        while True:
            axis, mid = int(rng.integers(2)), int(rng.integers(1, 5))
            cx = structure.crossover_at(parents[0], parents[1], axis, mid)
            if structure.is_valid(cx):
                break
        kids = [mut, cx, structure.sample_body(rng)]
        tab = inherit.build_tables(WALK, kids, parents, [[0, -1], [0, 1], [-1, -1]],
                                   [NO_CUT, [axis, mid], NO_CUT], rng)
        pp = stack([trained_like(gen * 10 + i, WALK, b) for i, b in enumerate(parents)])
        fp = stack([trained_like(gen * 10 + 5 + i, WALK, b) for i, b in enumerate(kids)])
        out = f(tab, pp, fp)
        jax.tree.map(np.testing.assert_array_equal, at(out, 2), at(fp, 2))   # fresh child
        assert tab.kind.tolist() == [inherit.KIND_MUTATION, inherit.KIND_CROSSOVER,
                                     inherit.KIND_FRESH]
    assert len(traces) == 1


def test_obs_stats_default_fresh_option_inherits():
    child = FIG4_CHILD
    I = inherit.input_size(WALK)
    rng = np.random.default_rng(0)
    pst = core.RunningStats(mean=rng.normal(size=(1, I)), var=rng.uniform(1, 2, size=(1, I)),
                            count=np.array([1234.0]))
    fst = jax.vmap(lambda _: core.stats_init(I, jnp.float64))(jnp.arange(1))
    for opt in (False, True):
        tab = inherit.build_tables(WALK, child[None], FIG4_PARENT[None], [[0, -1]], [NO_CUT],
                                   rng, options=inherit.InheritOptions(inherit_obs_stats=opt))
        got = inherit.apply_obs_stats(tab, pst, fst)
        if not opt:
            assert got is fst
            continue
        src = tab.in_src[0, 0]
        par = src == inherit.PARENT1
        assert par[:2].all() and par.sum() == 2 + 2 * 4
        np.testing.assert_array_equal(np.asarray(got.mean[0])[par], pst.mean[0][par])
        np.testing.assert_array_equal(np.asarray(got.var[0])[~par], 1.0)
        assert float(got.count[0]) == 1234.0


def test_validation_errors():
    rng = np.random.default_rng(0)
    a, b = FIG4_PARENT, FIG4_CHILD
    disconnected = np.zeros((5, 5), int)
    disconnected[0, 0] = disconnected[4, 4] = 3
    build = functools.partial(inherit.build_tables, rng=rng)
    with pytest.raises(ValueError, match="unknown task"):
        build("Walker-v9", b[None], a[None], [[0, -1]], [NO_CUT])
    with pytest.raises(ValueError, match=r"child_bodies\[0\] is not a valid body"):
        build(WALK, disconnected[None], a[None], [[0, -1]], [NO_CUT])
    with pytest.raises(ValueError, match="shape"):
        build(WALK, b, a[None], [[0, -1]], [NO_CUT])
    with pytest.raises(ValueError, match="parent_idx"):
        build(WALK, b[None], a[None], [[1, -1]], [NO_CUT])
    with pytest.raises(ValueError, match="cuts"):
        build(WALK, b[None], a[None], [[0, -1]], [[0, 2]])
    with pytest.raises(ValueError, match="not crossover_at"):
        build(WALK, b[None], np.stack([a, b]), [[1, 0]], [[0, 2]])
    tab = build(WALK, b[None], a[None], [[0, -1]], [NO_CUT])
    carrier = stack([trained_like(0, "Carrier-v0", a)])
    with pytest.raises(ValueError, match="another task"):
        inherit.apply(tab, carrier, stack([trained_like(1, WALK, b)]))
    with pytest.raises(ValueError, match="another task or batch"):
        inherit.apply(tab, stack([trained_like(0, WALK, a)]),
                      stack([trained_like(1, WALK, b)] * 2))
