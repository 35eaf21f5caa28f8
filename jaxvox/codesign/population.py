"""The population of a co-design run: robots, elite selection and children (mutation or
crossover of elites).

    el = elites(pop, k)                                   # the k fittest (ties: lower slot)
    child = make_child(rng, el, seen, cfg, gen, slot)     # a valid body never seen before
"""
from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np

from jaxvox.codesign import structure as S
from jaxvox.codesign.config import EvolveConfig



@dataclasses.dataclass
class Robot:
    gen: int                           # generation of birth (folder gen_GG)
    id: int                            # slot (folder id_II)
    body: np.ndarray                   # (5, 5) int64
    operator: str                      # "sample" | "mutation" | "crossover"
    parents: list                      # [[gen, id], ...] of the parents
    cut: list | None = None            # [axis, mid] of a crossover child
    inherited: bool = False
    fitness: float | None = None       # best evaluation return; None: not trained
    best_update: int | None = None
    params: Any = None                 # best params (host arrays), None until trained
    obs_stats: Any = None

    def info(self) -> dict:
        return {"gen": self.gen, "id": self.id, "body": self.body, "operator": self.operator,
                "parents": self.parents, "cut": self.cut, "inherited": self.inherited,
                "trained": self.fitness is not None, "fitness": self.fitness,
                "best_update": self.best_update}


def _sel_fitness(r: Robot) -> float:
    f = r.fitness
    return -math.inf if f is None or not math.isfinite(f) else f


def elites(pop: list[Robot], n: int) -> list[Robot]:
    """The `n` fittest robots (ties: lower slot first)."""
    order = sorted(range(len(pop)), key=lambda i: (-_sel_fitness(pop[i]), i))
    return [pop[i] for i in order[:n]]


def make_child(rng: np.random.Generator, parents: list[Robot], seen: set, cfg: EvolveConfig,
               gen: int, slot: int, max_tries: int = 100) -> Robot:
    """One valid unseen child of the elites (docs/codesign.md §1.4, §2): crossover with probability
    `crossover_rate` (two distinct elites in random order), else mutation of a random elite.
    An operator that gives up flips the coin again, up to `max_tries` times."""
    for _ in range(max_tries):
        if len(parents) >= 2 and rng.random() < cfg.crossover_rate:
            i, j = (int(k) for k in rng.choice(len(parents), size=2, replace=False))
            res = S.crossover(rng, parents[i].body, parents[j].body, seen)
            if res is not None:
                body, axis, mid = res
                return Robot(gen, slot, body, "crossover",
                             [[parents[i].gen, parents[i].id], [parents[j].gen, parents[j].id]],
                             cut=[axis, mid])
        else:
            p = parents[int(rng.integers(len(parents)))]
            body = S.mutate(rng, p.body, seen, rate=cfg.mutation_rate)
            if body is not None:
                return Robot(gen, slot, body, "mutation", [[p.gen, p.id]])
    raise RuntimeError(f"no new valid body for slot {slot} of generation {gen} after "
                       f"{max_tries} tries: the elites' neighbourhood is exhausted")


def next_generation(rng: np.random.Generator, cfg: EvolveConfig, gen: int, pop: list[Robot],
                    seen: set, n_trained: int) -> tuple[list[Robot], list[Robot], list[int]]:
    """(robots born, the new population by slot, the surviving slots) of generation `gen`:
    `population` sampled bodies for generation 0, else the elites of `pop` kept in their slots
    (docs/codesign.md §1.3) and a child in every other slot. Registers new bodies in `seen`."""
    if gen == 0:
        born = []
        for slot in range(cfg.population):
            body = S.sample_body(rng, seen=seen)
            seen.add(S.body_hash(body))
            born.append(Robot(0, slot, body, "sample", []))
        return born, born, []
    k = S.survivor_count(n_trained, cfg.budget, cfg.population, cfg.elite_rate_high,
                         cfg.elite_rate_low)
    el = elites(pop, k)
    keep = {r.id for r in el}
    born, new_pop = [], []
    for slot, old in enumerate(pop):
        if slot in keep:
            new_pop.append(old)
            continue
        child = make_child(rng, el, seen, cfg, gen, slot)
        seen.add(S.body_hash(child.body))
        born.append(child)
        new_pop.append(child)
    return born, new_pop, sorted(keep)
