"""Hand-made run folders of `jaxvox.evolve`'s layout, with chosen fitness values (no training).

`make_run(path, best=[...], ...)` writes a run whose best fitness so far after generation g is
`best[g]`: generation g's first-born robot has fitness best[g], its other new robots lower.
Every robot gets a curve.csv whose evaluations are at updates 0, 2, 4 with returns
(fitness - jump, fitness - 0.25, fitness), `jump` = `JUMP_INHERITED` for inherited children,
`JUMP_FRESH` otherwise, so the first evaluation of each child is known in advance.
"""
from __future__ import annotations

import numpy as np

from jaxvox.codesign import runfolder as rf
from jaxvox.codesign import structure as S
from jaxvox.codesign.config import EvolveConfig

JUMP_INHERITED = 0.5
JUMP_FRESH = 2.0
CURVE_UPDATES = 5


def curve_rows(fitness: float, inherited: bool) -> tuple[list, list]:
    jump = JUMP_INHERITED if inherited else JUMP_FRESH
    ev = {0: fitness - jump, 2: fitness - 0.25, 4: fitness}
    rows = [[j, (j + 1) * 512, repr(ev[j]) if j in ev else "", "", 0]
            for j in range(CURVE_UPDATES)]
    return ["update", "env_steps", "eval_return", "train_return", "train_episodes"], rows


def children_per_gen(population: int, n_gens: int) -> list[int]:
    """Robots born per generation: the population, then population - 2 (2 elites)."""
    return [population] + [population - 2] * (n_gens - 1)


def make_run(path, best, *, task="Carrier-v0", method="baseline", crossover_rate=0.0,
             seed=0, population=4, ppo_updates=600, eval_interval=50, controllers=False,
             gen0_seed=None, children_key=None) -> dict:
    """Write the run folder; returns {(gen, id): info} of its robots.

    Generation 0 depends only on (`gen0_seed` or `seed`, population, best[0]), so the arms of
    one seed share it byte for byte, as the experiment runner makes them. The children's
    bodies depend on (seed, generation, `children_key`; default: whether the method is
    lamarck): runs of one seed and key have the same children's bodies in the same slots."""
    born = children_per_gen(population, len(best))
    budget = int(sum(born))
    cfg = EvolveConfig(task=task, method=method, crossover_rate=crossover_rate,
                       population=population, budget=budget, ppo_updates=ppo_updates,
                       eval_interval=eval_interval, seed=seed)
    cfg.validate()
    rf.write_json(path / rf.CONFIG, cfg.to_json())
    rng = np.random.default_rng([gen0_seed if gen0_seed is not None else seed, 99])
    seen: set = set()
    pop: list[dict] = []
    records, robots = [], {}
    n = 0
    for g, (b, top) in enumerate(zip(born, best)):
        fits = [top] + [top - 1.0 - 0.1 * k for k in range(b - 1)]
        if g == 0:
            slots = list(range(population))
            elites: list[dict] = []
        else:
            key = int(method == "lamarck") if children_key is None else children_key
            rng = np.random.default_rng([seed, 1000 + g, key])
            order = sorted(range(population), key=lambda i: (-pop[i]["fitness"], i))
            elites = [pop[i] for i in order[:2]]
            slots = sorted(order[2:2 + b])
        new = []
        for slot, f in zip(slots, fits):
            body = S.sample_body(rng, seen=seen)
            seen.add(S.body_hash(body))
            if g == 0:
                op, parents, cut = "sample", [], None
            elif crossover_rate and slot % 2:
                op, cut = "crossover", [0, 2]
                parents = [[e["gen"], e["id"]] for e in elites]
            else:
                op, cut = "mutation", None
                e = elites[slot % len(elites)]
                parents = [[e["gen"], e["id"]]]
            inherited = g > 0 and method == "lamarck"
            info = {"gen": g, "id": slot, "body": body, "operator": op, "parents": parents,
                    "cut": cut, "inherited": inherited, "trained": True, "fitness": float(f),
                    "best_update": 4}
            ctrl = None
            if controllers:
                ctrl = _fresh_controller(cfg, body, g, slot)
            rf.save_robot(path, info, ctrl, curve_rows(float(f), inherited))
            robots[(g, slot)] = info
            new.append(info)
            n += 1
        by_slot = {r["id"]: r for r in new}
        pop = [by_slot.get(i, pop[i] if pop else None) for i in range(population)]
        rec = {"gen": g, "n_trained": n, "slots": [[r["gen"], r["id"]] for r in pop],
               "survivors": sorted(e["id"] for e in elites), "born": sorted(by_slot),
               "fitness": [r["fitness"] for r in pop]}
        rf.write_json(rf.gen_dir(path, g) / rf.GENERATION, rec)
        records.append(rec)
    rf.write_fitness_csv(path, records)
    return robots


def _fresh_controller(cfg, body, g, slot) -> bytes:
    import jax

    from jaxvox.codesign.trainer import fresh_controller
    params, stats = fresh_controller(cfg, body)
    return rf.controller_bytes(jax.device_get(params), jax.device_get(stats))


def fake_gif(path, color=(252, 140, 56), frames=3) -> None:
    """A small GIF in `color` with a white square moving (stands in for a rendered episode)."""
    from PIL import Image, ImageDraw
    ims = []
    for k in range(frames):
        im = Image.new("RGB", (96, 48), tuple(color))
        ImageDraw.Draw(im).rectangle([8 + 20 * k, 16, 24 + 20 * k, 32], fill=(255, 255, 255))
        ims.append(im)
    ims[0].save(path, format="GIF", save_all=True, append_images=ims[1:], loop=0, duration=40)
