"""The GA's host-side pieces of `jaxvox.evolve` on hand-built populations: elite selection,
child making, and the padded batch sizes a run compiles for. No JAX, no training."""
from __future__ import annotations

import math

import numpy as np
import pytest

from jaxvox.codesign import structure as S
from jaxvox.codesign.config import EvolveConfig
from jaxvox.codesign.population import Robot, elites, make_child
from jaxvox.codesign.trainer import bucket


def _robot(slot, fitness, seed=None):
    body = S.sample_body(np.random.default_rng(100 + (slot if seed is None else seed)))
    return Robot(0, slot, body, "sample", [], fitness=fitness)


def test_elites_fittest_first_ties_to_lower_slot_untrained_last():
    pop = [_robot(0, 1.0), _robot(1, None), _robot(2, 3.0), _robot(3, 1.0),
           _robot(4, float("nan")), _robot(5, -2.0)]
    assert [r.id for r in elites(pop, 4)] == [2, 0, 3, 5]
    assert [r.id for r in elites(pop, 6)][4:] == [1, 4]      # untrained / NaN: never before


def test_make_child_mutation_only_without_crossover():
    par = [_robot(0, 2.0), _robot(1, 1.0)]
    seen = {S.body_hash(p.body) for p in par}
    cfg = EvolveConfig(crossover_rate=0.0)
    rng = np.random.default_rng(0)
    for slot in range(2, 12):
        c = make_child(rng, par, seen, cfg, gen=3, slot=slot)
        assert c.operator == "mutation" and c.cut is None and (c.gen, c.id) == (3, slot)
        (pg, pid), = c.parents
        parent = par[pid]
        assert pg == 0 and S.is_valid(c.body) and S.body_hash(c.body) not in seen
        assert not np.array_equal(c.body, parent.body)
        # a mutation redraws few voxels (rate 0.1 of 25): the child stays near its parent
        assert int((c.body != parent.body).sum()) <= 12
        seen.add(S.body_hash(c.body))


def test_make_child_crossover_joins_two_distinct_elites_at_its_cut():
    par = [_robot(k, float(k)) for k in range(4)]
    seen = {S.body_hash(p.body) for p in par}
    cfg = EvolveConfig(crossover_rate=1.0)
    rng = np.random.default_rng(1)
    n_cross = 0
    for slot in range(20):
        c = make_child(rng, par, seen, cfg, gen=1, slot=slot)
        seen.add(S.body_hash(c.body))
        if c.operator == "mutation":              # only after a crossover gave up
            continue
        n_cross += 1
        (g1, i1), (g2, i2) = c.parents
        assert i1 != i2 and g1 == g2 == 0
        axis, mid = c.cut
        assert axis in (0, 1) and 1 <= mid <= 4
        assert np.array_equal(c.body, S.crossover_at(par[i1].body, par[i2].body, axis, mid))
        assert S.is_valid(c.body)
    assert n_cross >= 15


def test_make_child_is_reproducible_from_its_generator():
    par = [_robot(k, float(k)) for k in range(3)]
    cfg = EvolveConfig(crossover_rate=0.5)

    def children(seed):
        rng, seen = np.random.default_rng(seed), {S.body_hash(p.body) for p in par}
        out = []
        for slot in range(8):
            c = make_child(rng, par, seen, cfg, 1, slot)
            seen.add(S.body_hash(c.body))
            out.append((c.operator, c.parents, c.cut, c.body.tolist()))
        return out

    assert children(7) == children(7)
    assert children(7) != children(8)


def test_make_child_gives_up_with_a_clear_error():
    par = [_robot(0, 1.0)]                         # one elite: no crossover possible
    cfg = EvolveConfig(mutation_rate=0.0)          # every mutant is a copy of its parent
    with pytest.raises(RuntimeError, match="no new valid body for slot 4 of generation 2"):
        make_child(np.random.default_rng(0), par, {S.body_hash(par[0].body)}, cfg, 2, 4,
                   max_tries=3)


def test_bucket_quarters_of_the_population():
    assert [bucket(n, 25) for n in (1, 7, 8, 13, 14, 19, 20, 25)] == [7, 7, 13, 13, 19, 19,
                                                                       25, 25]
    assert [bucket(n, 3) for n in (1, 2, 3)] == [1, 2, 3]
    for pop in range(3, 80):
        sizes = {bucket(n, pop) for n in range(1, pop + 1)}
        assert len(sizes) <= 4 and max(sizes) == pop
        for n in range(1, pop + 1):
            b = bucket(n, pop)
            assert n <= b <= pop and b - n < math.ceil(pop / 4) + 1
