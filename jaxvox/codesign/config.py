"""What determines a co-design run: `EvolveConfig` (saved as the run folder's config.json) and
the paper's budgets.

    cfg = EvolveConfig(task="Walker-v0", population=25, budget=250)
    cfg.validate()                      # ConfigError naming the bad setting
    pcfg = cfg.ppo_config()             # the PPO settings each robot is trained with
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

import sim

from jaxvox.codesign import structure as S
from jaxvox.codesign.runfolder import RunFolderError
from jaxvox.envs import tasks as T
from jaxvox.envs.tasks import TASK_NAMES
from jaxvox.rl.ppo import PPOConfig

#: Robots trained per run in the paper's experiments (docs/codesign.md §4); Walker-v0 as BridgeWalker-v0.
PAPER_BUDGETS = {
    "Walker-v0": 250, "BridgeWalker-v0": 250, "BidirectionalWalker-v0": 750,
    "ObstacleTraverser-v1": 750, "Carrier-v0": 500, "Carrier-v1": 330, "Pusher-v0": 750,
}
METHODS = ("lamarck", "baseline")
FORMAT_VERSION = 1


class ConfigError(ValueError):
    """Settings that cannot make a run (the message says which and why)."""


@dataclasses.dataclass(frozen=True)
class EvolveConfig:
    """Everything that determines a run (saved as config.json; a resume must match it)."""
    task: str = "Walker-v0"
    method: str = "lamarck"            # "lamarck": inherit parents' controllers; "baseline": fresh
    crossover_rate: float = 0.0        # probability that a child comes from crossover
    mutation_rate: float = 0.1
    population: int = 6
    budget: int = 12                   # robots trained in the whole run
    elite_rate_high: float = 0.6
    elite_rate_low: float = 0.0        # the paper's text and evogym; the Lamarck code uses 0.1
    ppo_updates: int = 8
    ppo_envs: int = 4
    ppo_steps: int = 128
    eval_interval: int = 4
    episode_steps: int | None = None   # time limit of training/evaluation episodes; None: task's
    mode: str = "fast"
    precision: str = "float64"         # the simulator's; "float32": fast mode (sim.precision)
    share_hv: bool = True              # H and V actuators at one cell inherit from each other
    inherit_obs_stats: bool = False    # the reference discards the normaliser statistics
    seed: int = 0
    format: int = FORMAT_VERSION

    def validate(self) -> None:
        if self.task not in TASK_NAMES:
            raise ConfigError(f"unknown task {self.task!r}; known: {', '.join(TASK_NAMES)}")
        if self.method not in METHODS:
            raise ConfigError(f"unknown method {self.method!r}; choose one of {METHODS}")
        if self.population < 3:
            raise ConfigError(f"population must be at least 3 (2 elites + 1 child), "
                             f"got {self.population}")
        if self.budget < self.population:
            raise ConfigError(f"budget ({self.budget}) must be at least the population "
                             f"({self.population}): generation 0 trains the whole population")
        for name in ("crossover_rate", "mutation_rate", "elite_rate_high", "elite_rate_low"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ConfigError(f"{name.replace('_', '-')} must be in [0, 1], got {v}")
        if self.elite_rate_low > self.elite_rate_high:
            raise ConfigError("elite-rate-low must not exceed elite-rate-high")
        for name in ("ppo_updates", "ppo_envs", "ppo_steps", "eval_interval", "episode_steps"):
            v = getattr(self, name)
            if v is not None and v < 1:
                raise ConfigError(f"{name.replace('_', '-')} must be positive")
        if (self.ppo_envs * self.ppo_steps) % 4:
            raise ConfigError("ppo-envs x ppo-steps must be divisible by 4 (minibatches)")
        if self.mode not in ("fast", "exact"):
            raise ConfigError(f"mode must be 'fast' or 'exact', got {self.mode!r}")
        try:
            sim.check_precision(self.precision, self.mode, T.get(self.task).world)
        except sim.PrecisionError as e:
            raise ConfigError(str(e)) from None
        try:
            S.generation_schedule(self.budget, self.population, self.elite_rate_high,
                                  self.elite_rate_low)
        except ValueError as e:
            raise ConfigError(str(e)) from None

    def ppo_config(self):
        return PPOConfig(task=self.task, mode=self.mode, precision=self.precision,
                         num_envs=self.ppo_envs,
                         num_steps=self.ppo_steps, num_updates=self.ppo_updates,
                         eval_interval=self.eval_interval,
                         max_episode_steps=self.episode_steps)

    def to_json(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_json(cls, d: dict, path: Path) -> "EvolveConfig":
        names = {f.name for f in dataclasses.fields(cls)}
        if not isinstance(d, dict) or set(d) - names or "task" not in d:
            raise RunFolderError(f"{path} is not a jaxvox.evolve config "
                                 f"(unexpected fields: {sorted(set(d) - names)})")
        if d.get("format") != FORMAT_VERSION:
            raise RunFolderError(f"{path}: run format {d.get('format')} is not "
                                 f"{FORMAT_VERSION}")
        return cls(**d)
