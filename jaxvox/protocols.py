"""The experiment's protocols and grid: what `python -m jaxvox.experiment` runs.

A protocol (`PROTOCOLS`, changed with `customise`) fixes the co-design settings of a grid of
tasks x seeds x arms; the arms are the paper's three (Harada & Iba, GECCO '24, `ARMS`). Each
cell of the grid is a `RunSpec`: an ordinary `python -m jaxvox.evolve` run folder and the
evolve arguments that make it (`evolve_args`, `config_of`). `describe` prints a grid and its
cost from the measured rates (`RATES`).
"""
from __future__ import annotations

import dataclasses

from jaxvox import analysis, evolve
from jaxvox.codesign.config import PAPER_BUDGETS

#: arm name -> (evolve --method, --crossover-rate)
ARMS = {
    "lamarck-cx": ("lamarck", 0.5),
    "lamarck": ("lamarck", 0.0),
    "baseline": ("baseline", 0.0),
}

#: measured seconds per robot-update (task -> (seconds, how)): the dry run's cost estimate
RATES = {
    "Carrier-v0": (0.50, "2026-12-24, 2-core AMD EPYC, 10 bodies: 40 and 80 updates, 236 s "
                         "and 423 s"),
    "BridgeWalker-v0": (0.50, "2026-12-24, 2-core AMD EPYC, the cpu10h grid's seed 2"),
    "Walker-v0": (0.091, "2026-12-24, 2-core AMD EPYC, a paper-size generation of 25 bodies"),
}

#: The paper's tasks (its section 4.2), in the order the issue asks for them.
PAPER_TASKS = ("BridgeWalker-v0", "Carrier-v0", "Carrier-v1", "BidirectionalWalker-v0",
               "ObstacleTraverser-v1", "Pusher-v0")

#: config fields that generation 0 does not depend on (arms differing only here share it)
GEN0_FREE = frozenset({"method", "crossover_rate", "mutation_rate", "elite_rate_high",
                       "elite_rate_low", "share_hv", "inherit_obs_stats", "budget"})


@dataclasses.dataclass(frozen=True)
class Protocol:
    """The settings of every run of an experiment (what differs between runs: task, arm, seed)."""
    name: str
    about: str
    population: int
    budgets: tuple             # ((task, robots trained), ...); a task not listed gets `budget`
    budget: int
    ppo_updates: int
    eval_interval: int
    seeds: tuple
    tasks: tuple
    ppo_envs: int = 4
    ppo_steps: int = 128
    episode_steps: int | None = None
    elite_rate_low: float = 0.0
    for_results: bool = True   # False: a plumbing test, not a test of any claim
    precision: str = "float64" # the simulator's (float32: fast mode, docs/engine.md "float32")

    def budget_of(self, task: str) -> int:
        return dict(self.budgets).get(task, self.budget)

    def robot_updates(self, task: str, arms: int, share_gen0: bool = True) -> int:
        """PPO robot-updates of one seed's arms of `task` (generation 0 once if shared)."""
        b = self.budget_of(task)
        robots = arms * b - (arms - 1) * self.population * share_gen0
        return robots * self.ppo_updates

    def to_json(self) -> dict:
        d = dataclasses.asdict(self)
        d["budgets"] = dict(self.budgets)
        d["seeds"], d["tasks"] = list(self.seeds), list(self.tasks)
        return d

    @classmethod
    def from_json(cls, d: dict) -> "Protocol":
        d = dict(d)
        d["budgets"] = tuple(sorted(d["budgets"].items()))
        d["seeds"], d["tasks"] = tuple(d["seeds"]), tuple(d["tasks"])
        return cls(**d)


def _paper_budgets():
    return tuple(sorted((t, PAPER_BUDGETS[t]) for t in PAPER_TASKS))


PROTOCOLS = {
    "tiny": Protocol(
        "tiny", "plumbing test only (controllers do not learn in 3 updates): population 3, "
        "5 robots per run, 3 PPO updates of 2 envs x 16 steps, 20-step episodes, evaluation "
        "every 2 updates, seed 0, Walker-v0",
        population=3, budgets=(), budget=5, ppo_updates=3, eval_interval=2, seeds=(0,),
        tasks=("Walker-v0",), ppo_envs=2, ppo_steps=16, episode_steps=20, for_results=False),
    "cpu10h": Protocol(
        "cpu10h", "the largest BridgeWalker-v0 grid that fits ~10 h of the 2-core CPU at the "
        "rates measured on 2026-12-17 (0.86 s per robot-update with 10 bodies, 1.10 s with 6): "
        "population 10, 16 robots per run (one generation of 6 children per arm), 500 PPO "
        "updates of 4 envs x 128 steps, the task's episodes, evaluation every 25 updates, "
        "seeds 0-2; 42,000 robot-updates",
        population=10, budgets=(), budget=16, ppo_updates=500, eval_interval=25,
        seeds=(0, 1, 2), tasks=("BridgeWalker-v0",)),
    "ga-cpu": Protocol(
        "ga-cpu", "the paper's three claims on Carrier-v0 in 17-21 h of the 2-core CPU "
        "(0.47-0.53 s per robot-update measured on 2026-12-24 with 10 bodies; the rounds of "
        "15-24 children train side by side, which was faster per robot on BridgeWalker-v0): "
        "population 10, 40 robots per run (generation 0 shared by the arms, then 5 "
        "generations of 5, 6, 7, 8 and 4 children), 300 PPO updates of 4 envs x 128 steps, "
        "the task's episodes, evaluation every 25 updates, seeds 0-4; 150,000 robot-updates",
        population=10, budgets=(), budget=40, ppo_updates=300, eval_interval=25,
        seeds=(0, 1, 2, 3, 4), tasks=("Carrier-v0",)),
    "paper": Protocol(
        "paper", "the paper's (section 4.2): population 25, its budget per task "
        "(BridgeWalker-v0 250, Carrier-v0 500, Carrier-v1 330, BidirectionalWalker-v0, "
        "ObstacleTraverser-v1 and Pusher-v0 750), 1000 PPO updates of 4 envs x 128 steps, "
        "evaluation every 50 updates, seeds 0-2, the six tasks",
        population=25, budgets=_paper_budgets(), budget=250, ppo_updates=1000,
        eval_interval=50, seeds=(0, 1, 2), tasks=PAPER_TASKS),
}


def customise(p: Protocol, tasks=None, seeds=None, population=None, budget=None,
              ppo_updates=None, eval_interval=None, precision=None) -> Protocol:
    """`p` with a sub-grid (tasks, seeds) or changed sizes; sizes change the name."""
    changes, named = {}, []
    if tasks:
        changes["tasks"] = tuple(tasks)
    if seeds:
        changes["seeds"] = tuple(int(s) for s in seeds)
    for field, v in (("population", population), ("ppo_updates", ppo_updates),
                     ("eval_interval", eval_interval), ("precision", precision)):
        if v is not None and v != getattr(p, field):
            changes[field] = v
            named.append(f"{field}={v}")
    if budget is not None:
        changes["budget"], changes["budgets"] = budget, ()
        named.append(f"budget={budget}")
    if named:
        changes["name"] = f"{p.name}+{','.join(named)}"
        changes["about"] = p.about + f" (changed: {', '.join(named)})"
        if (ppo_updates or p.ppo_updates) < analysis.MIN_UPDATES:
            changes["for_results"] = False
    return dataclasses.replace(p, **changes)


@dataclasses.dataclass(frozen=True)
class RunSpec:
    task: str
    arm: str
    seed: int
    folder: str                 # relative to the experiment folder
    evolve_args: tuple          # `python -m jaxvox.evolve` arguments (without --out)

    @property
    def key(self) -> str:
        return f"{self.task}/{self.arm}/s{self.seed}"


def run_name(task: str, arm: str, seed: int) -> str:
    return f"{task}-{arm}-s{seed}"


def evolve_args(p: Protocol, task: str, arm: str, seed: int) -> list[str]:
    method, cx = ARMS[arm]
    a = ["--task", task, "--method", method, "--crossover-rate", repr(cx),
         "--population", str(p.population), "--budget", str(p.budget_of(task)),
         "--ppo-updates", str(p.ppo_updates), "--ppo-envs", str(p.ppo_envs),
         "--ppo-steps", str(p.ppo_steps), "--eval-interval", str(p.eval_interval),
         "--elite-rate-low", repr(p.elite_rate_low), "--seed", str(seed)]
    if p.episode_steps is not None:
        a += ["--episode-steps", str(p.episode_steps)]
    if p.precision != "float64":
        a += ["--precision", p.precision]
    return a


def grid(p: Protocol, arms) -> list[RunSpec]:
    """Every run, in the order they are run: task, then seed, then arm."""
    return [RunSpec(t, a, s, run_name(t, a, s), tuple(evolve_args(p, t, a, s)))
            for t in p.tasks for s in p.seeds for a in arms]


def config_of(spec: RunSpec):
    """The EvolveConfig evolve's own command line makes of the run's arguments."""
    cfg = evolve.config_from_args(evolve.parser().parse_args(list(spec.evolve_args)))
    cfg.validate()
    return cfg


def gen0_matches(a, b) -> bool:
    da, db = a.to_json(), b.to_json()
    return all(da[k] == db[k] for k in da if k not in GEN0_FREE)


def describe(p: Protocol, arms, share_gen0: bool) -> str:
    arm_s = ", ".join(f"{a} (--method {ARMS[a][0]} --crossover-rate {ARMS[a][1]})"
                      for a in arms)
    lines = [f"protocol {p.name}: {p.about}", f"arms: {arm_s}",
             f"{len(p.tasks)} task(s) x {len(p.seeds)} seed(s) x {len(arms)} arm(s) = "
             f"{len(p.tasks) * len(p.seeds) * len(arms)} runs"
             + (" (generation 0 shared by the arms of a task and seed)" if share_gen0 else "")]
    total = 0
    for t in p.tasks:
        ru = p.robot_updates(t, len(arms), share_gen0) * len(p.seeds)
        total += ru
        lines.append(f"  {t}: {p.budget_of(t)} robots per run, {ru:,} robot-updates "
                     f"({ru * p.ppo_envs * p.ppo_steps:,} env steps)")
    lines.append(f"total {total:,} robot-updates"
                 + ("" if p.for_results else f"; not meant for results (fewer than "
                                              f"{analysis.MIN_UPDATES} PPO updates per robot)"))
    hours = [(t, p.robot_updates(t, len(arms), share_gen0) * len(p.seeds) * RATES[t][0] / 3600)
             for t in p.tasks if t in RATES]
    for t, h in hours:
        lines.append(f"  {t}: ~{h:.1f} h at {RATES[t][0]} s per robot-update ({RATES[t][1]})")
    if hours and len(hours) == len(p.tasks):
        lines.append(f"cost: ~{sum(h for _, h in hours):.1f} h of this kind of machine")
    return "\n".join(lines)
