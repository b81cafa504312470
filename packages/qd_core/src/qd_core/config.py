"""The configs of a MAP-Elites run: frozen dataclasses, passed into functions, never global.
Every default of `qd evolve` is the one written here. This module imports no JAX, so the CLI
can show the defaults in its help without loading it."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields, replace
from typing import Any

from qmix_rl.config import NetworkConfig, PretrainConfig, QmixLossConfig, check_matmul_dtype

# Either side of the bundled 2s3z policy's movement share (~0.3): a target is a direction
# to pull in, and winning pulls back, so a seed lands between its target and its start.
DEFAULT_TARGETS: tuple[float, ...] = (0.0, 0.15, 0.6, 0.9)

# How a seed's shaping bonus measures its distance to a target (qd_core.shaping): "step"
# compares each step's value with the target, "episode" rewards each step by how much it
# brings the episode's running value closer to it, "auto" takes what the descriptors ask
# for (qd_core.descriptors.resolve_shaping: "step" on the thesis' two).
SHAPINGS = ("auto", "step", "episode")


@dataclass(frozen=True)
class DescriptorSpec:
    """One axis of the grid: a descriptor of qd_core.descriptors by name, the range of its
    raw value that the axis covers (mapped to [0, 1], clipped) and the number of equal bins
    it is cut into."""

    name: str
    low: float
    high: float
    bins: int = 10  # the thesis' 10 per axis

    def __post_init__(self):  # JSON gives ints for whole numbers
        object.__setattr__(self, "low", float(self.low))
        object.__setattr__(self, "high", float(self.high))
        object.__setattr__(self, "bins", int(self.bins))


# The thesis' grid: movement share over [0, 1], ally spread over [0, 8] map units.
DEFAULT_DESCRIPTORS: tuple[DescriptorSpec, ...] = (
    DescriptorSpec("movement_share", 0.0, 1.0), DescriptorSpec("ally_spread", 0.0, 8.0))
DEFAULT_DESCRIPTOR_TEXT = "movement_share,ally_spread"


def descriptor_specs(raw) -> tuple[DescriptorSpec, ...]:
    """DescriptorSpecs from a config's JSON (a list of {name, low, high, bins}); a run
    recorded before descriptors could be chosen used the thesis' two, one recorded before
    bins could be chosen 10 per axis."""
    if raw is None:
        return DEFAULT_DESCRIPTORS
    return tuple(s if isinstance(s, DescriptorSpec) else DescriptorSpec(**s) for s in raw)


# A team that wins at least this share of its fresh battles is strong: the bar of every
# count of strong cells (re-evaluation, growth's placement, --strong selections).
STRONG_WIN_RATE = 0.8

def seed_pretrain_defaults() -> PretrainConfig:
    """Training settings of a seed: the CPU-sized recipe of the bundled policy, a small
    replay (one per seed) and little exploration, since every seed starts strong. 1.5e6
    steps per seed made `builtin:2s3z_seeds`; at 2e5 the seeds move too little to help."""
    return PretrainConfig(
        total_steps=1_500_000, num_envs=16, gradient_steps=2, learning_rate=3e-4,
        buffer_size=500, learning_starts=2_048, eps_start=0.2, eps_finish=0.05,
        eps_decay=0.5, test_envs=128, train_matmul_dtype="float32",
    )


@dataclass(frozen=True)
class SeedsConfig:
    """One `qd seeds` run (shaped copies of a team, qd_core.shaping). `train.total_steps` is per seed; `train.network` is replaced by
    the init policy's sizes."""

    init_policy: str = "builtin:2s3z"
    targets: tuple[float, ...] = DEFAULT_TARGETS  # movement shares, one seed each
    weight: float = 0.05
    # Ally spreads, one per seed, or () for no spread term.
    spread_targets: tuple[float, ...] = ()
    spread_weight: float = 0.1
    train: PretrainConfig = field(default_factory=seed_pretrain_defaults)
    # What `targets` and `spread_targets` aim at: the first and the second of these
    # descriptors, each target in its [0, 1] units (growth shapes toward its run's cells).
    descriptors: tuple[DescriptorSpec, ...] = DEFAULT_DESCRIPTORS
    shaping: str = "auto"  # one of SHAPINGS

    def __post_init__(self):  # JSON gives lists
        object.__setattr__(self, "targets", tuple(map(float, self.targets)))
        object.__setattr__(self, "spread_targets", tuple(map(float, self.spread_targets)))
        object.__setattr__(self, "descriptors", descriptor_specs(self.descriptors))

    def validate(self) -> None:
        from qd_core.descriptors import check_descriptors, resolve_shaping

        check_descriptors(self.descriptors)
        if not self.targets:
            raise ValueError("give at least one behaviour target")
        first, second = (d.name.replace("_", " ") for d in self.descriptors)
        for t in self.targets:
            if not 0.0 <= t <= 1.0:
                raise ValueError(f"a target is a {first} in [0, 1], got {t}")
        if not self.weight > 0:
            raise ValueError(f"the shaping weight must be positive, got {self.weight}")
        resolve_shaping(self.shaping, self.descriptors)
        if self.spread_targets:
            if len(self.spread_targets) != len(self.targets):
                raise ValueError(
                    f"give one spread target per movement target or none: "
                    f"{len(self.spread_targets)} spread targets for {len(self.targets)} seeds")
            for t in self.spread_targets:
                if not 0.0 <= t <= 1.0:
                    raise ValueError(f"a spread target is a value of {second} in [0, 1], "
                                     f"got {t}")
            if not self.spread_weight > 0:
                raise ValueError(
                    f"the spread shaping weight must be positive, got {self.spread_weight}")
        self.train.validate()

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


PG_PARENTS = ("uniform", "frontier")  # see EmitterConfig.pg_parents
PG_AIMS = ("return", "neighbours")  # see EmitterConfig.pg_aim


@dataclass(frozen=True)
class EmitterConfig:
    pg_offspring: int = 3
    ga_offspring: int = 2
    gradient_steps: int = 10
    minibatch_episodes: int = 32
    learning_rate: float = 5e-5
    max_grad_norm: float = 10.0
    tau: float = 0.1  # offspring = tau * trained + (1 - tau) * parent
    buffer_episodes: int = 4000  # 50 iterations of 5 offspring x 16 envs
    iso_sigma: float = 0.005
    line_sigma: float = 0.05
    # Offspring that differ from their parent only in the biases of the agent network's Q
    # head, by head_sigma * N(0, I): one bias per action, so the mutation shifts which
    # actions a team prefers (how often it moves rather than attacks, which way, whom it
    # targets) while the rest of what it learnt stays. On builtin:2s3z, sigma 0.03 keeps
    # 11 of 16 such offspring above 80 % over three neighbouring cells (docs/repertoire.md).
    head_offspring: int = 0
    head_sigma: float = 0.03
    # Which elites PG offspring are trained from: "uniform" over the filled cells (the
    # thesis) or "frontier", the cells at the edge of the region whose elites score at least
    # `frontier_fitness` (qd_core.selection). Teams that win 80-85 % of 512 re-evaluation
    # battles store about 2.2.
    pg_parents: str = "uniform"
    frontier_fitness: float = 2.2
    # What PG offspring are trained toward: "return" (the thesis) or "neighbours", return
    # plus the behaviour of a neighbouring cell of their parent's whose elite scores below
    # `frontier_fitness` and below the parent (qd_core.aiming), through qd_core.shaping's
    # bonus on the replayed rewards with these weights (per step; the movement and the
    # spread term).
    pg_aim: str = "return"
    aim_weight: float = 0.1
    aim_spread_weight: float = 0.4
    # Shares of an unpacked minibatch's steps at which gradient steps may pack its episodes
    # (qmix_rl.packing); () never packs. More levels fit lengths more tightly but each one
    # compiles its own gradient step.
    pack_shares: tuple[float, ...] = (0.5, 0.625, 0.75)
    train_matmul_dtype: str = "float32"  # see qmix_rl's PretrainConfig

    def __post_init__(self):
        object.__setattr__(self, "pack_shares", tuple(self.pack_shares))  # JSON gives lists

    @property
    def batch_size(self) -> int:
        return self.pg_offspring + self.head_offspring + self.ga_offspring


@dataclass(frozen=True)
class EvolveConfig:
    """One MAP-Elites run; defaults are the thesis' headline configuration."""

    scenario: str = "2s3z"
    total_steps: int = 100_000_000  # env steps = iterations x batch x num_envs x max_steps
    num_envs: int = 16  # scoring envs per offspring, one episode each
    random_init: int = 5  # random genotypes in the initial population (besides seeds)
    # Every `rescore_every` iterations each elite is scored again on `rescore_envs` fresh envs
    # and its stored fitness becomes the mean of all its scores, weighted by their envs: a
    # team kept for one lucky score loses that luck, and a stronger challenger can take its
    # cell. 0 never re-scores (the thesis).
    rescore_every: int = 0
    rescore_envs: int = 32
    # An offspring whose score would take a cell (an empty one, or above its elite's stored
    # fitness) is scored again on `confirm_envs` fresh envs and judged on the env-weighted
    # mean of both scores, so that one lucky few-battle score does not displace a stronger
    # team: most offspring fail to enter and cost nothing more. 0 never confirms (the thesis).
    confirm_envs: int = 0
    # The grid's two axes (qd_core.descriptors); fitness is eq 3.2 whatever they are.
    descriptors: tuple[DescriptorSpec, ...] = DEFAULT_DESCRIPTORS
    # > 0: when the run ends, every elite and every seed policy plays this many fresh
    # battles, and the repertoire written keeps one team per cell where they play, the
    # stronger, and every other elite in its stored cell where no team plays
    # (qd_core.placement): a strong team that a luckier, weaker offspring displaced from its
    # stored cell is kept. The run state keeps MAP-Elites' own grid. 0: the repertoire is
    # MAP-Elites' grid as it is (the thesis).
    placement_envs: int = 0
    seed: int = 0
    checkpoint_every: int = 100  # iterations between saves of the full run state
    chunk_iterations: int = 10  # iterations per compiled call (progress granularity)
    network: NetworkConfig = field(default_factory=NetworkConfig)
    emitter: EmitterConfig = field(default_factory=EmitterConfig)
    loss: QmixLossConfig = field(default_factory=QmixLossConfig)

    def __post_init__(self):  # JSON gives lists of dicts
        object.__setattr__(self, "descriptors", descriptor_specs(self.descriptors))

    def env_steps_per_iteration(self, max_steps: int) -> int:
        # The thesis counts every scoring env as a full episode of max_steps steps.
        return self.emitter.batch_size * self.num_envs * max_steps

    def total_iterations(self, max_steps: int) -> int:
        return self.total_steps // self.env_steps_per_iteration(max_steps)

    def validate(self, max_steps: int = 100) -> None:
        """Raise ValueError naming the bad setting and what would be valid."""
        from qd_core.descriptors import check_descriptors
        from smax_runtime.env import check_scenario

        if self.placement_envs < 0:
            raise ValueError(f"placement_envs must be >= 0 (0: none), got {self.placement_envs}")
        check_scenario(self.scenario)
        check_descriptors(self.descriptors)
        e = self.emitter
        if e.pg_aim == "neighbours" and self.descriptors != DEFAULT_DESCRIPTORS:
            raise ValueError("pg_aim neighbours shapes toward movement share and ally spread "
                             "only; use it with the default descriptors")
        for name, value in (("num_envs", self.num_envs), ("checkpoint_every", self.checkpoint_every),
                            ("chunk_iterations", self.chunk_iterations),
                            ("batch_size", e.batch_size), ("gradient_steps", e.gradient_steps),
                            ("minibatch_episodes", e.minibatch_episodes),
                            ("buffer_episodes", e.buffer_episodes)):
            if value <= 0:
                raise ValueError(f"{name} must be a positive integer, got {value}")
        if min(e.pg_offspring, e.head_offspring, e.ga_offspring) < 0:
            raise ValueError(
                f"offspring counts cannot be negative (pg {e.pg_offspring}, head "
                f"{e.head_offspring}, ga {e.ga_offspring})"
            )
        if self.rescore_every < 0 or self.rescore_envs <= 0:
            raise ValueError(
                f"rescore_every must be >= 0 (0: never) and rescore_envs positive, got "
                f"{self.rescore_every} and {self.rescore_envs}"
            )
        if self.confirm_envs < 0:
            raise ValueError(f"confirm_envs must be >= 0 (0: never), got {self.confirm_envs}")
        if self.random_init < 0:
            raise ValueError(f"random_init cannot be negative, got {self.random_init}")
        if e.pg_parents not in PG_PARENTS:
            raise ValueError(f"pg_parents must be one of {', '.join(PG_PARENTS)}, got "
                             f"{e.pg_parents!r}")
        if e.pg_aim not in PG_AIMS:
            raise ValueError(f"pg_aim must be one of {', '.join(PG_AIMS)}, got {e.pg_aim!r}")
        if e.aim_weight < 0 or e.aim_spread_weight < 0:
            raise ValueError(f"aim_weight and aim_spread_weight must be >= 0, got "
                             f"{e.aim_weight} and {e.aim_spread_weight}")
        if not 0 < e.tau <= 1:
            raise ValueError(f"tau must be in (0, 1], got {e.tau}")
        check_matmul_dtype(e.train_matmul_dtype)
        if not all(0 < s < 1 for s in e.pack_shares):
            raise ValueError(f"pack_shares must lie in (0, 1), got {list(e.pack_shares)}")
        if e.learning_rate <= 0 or min(e.iso_sigma, e.line_sigma, e.head_sigma) < 0:
            raise ValueError("learning_rate must be positive and the mutation sigmas "
                             "non-negative")
        if e.pg_offspring and e.buffer_episodes < e.minibatch_episodes:
            raise ValueError(
                f"buffer_episodes ({e.buffer_episodes}) must hold at least one minibatch "
                f"({e.minibatch_episodes} episodes)"
            )
        per_iteration = self.env_steps_per_iteration(max_steps)
        if self.total_steps < per_iteration:
            raise ValueError(
                f"total_steps ({self.total_steps:,}) is less than one iteration "
                f"(batch {e.batch_size} x {self.num_envs} envs x {max_steps} steps = "
                f"{per_iteration:,})"
            )
        self.network.validate()

    def resolved(self) -> "EvolveConfig":
        """This config with "auto" settings replaced by what they mean on the machine running it."""
        from smax_runtime.precision import resolve_matmul_dtype

        dtype = resolve_matmul_dtype(self.emitter.train_matmul_dtype, self.network.hidden_size)
        return replace(self, emitter=replace(self.emitter, train_matmul_dtype=dtype))

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "EvolveConfig":
        d = dict(d)
        unknown = set(d) - {f.name for f in fields(cls)}
        if unknown:
            raise ValueError(f"unknown evolve settings: {sorted(unknown)}")
        for name, kind in (("network", NetworkConfig), ("emitter", EmitterConfig),
                           ("loss", QmixLossConfig)):
            if name in d:
                d[name] = kind(**d[name])
        return cls(**d)


# --- growth (qd_core.growth) ---------------------------------------------------------------

def growth_seed_defaults() -> SeedsConfig:
    """The shaping of a growth seed: `qd seeds`' recipe with twice its learning rate for a
    third of its steps, with the spread term on (growth aims at cells, so at both
    descriptors). At 6e-4 a seed passes through about as many strong cells in 5e5 steps as
    at 3e-4 in 1e6; at 1.2e-3 fewer (docs/findings.md, "A growth seed's learning rate")."""
    return SeedsConfig(train=replace(seed_pretrain_defaults(), total_steps=500_000,
                                     learning_rate=6e-4))


def growth_evolve_defaults() -> EvolveConfig:
    """The MAP-Elites stage of a round: the demo's search (five Iso+LineDD offspring,
    32 scoring envs and 32 more for an entrant), no random teams; its length is
    `GrowthConfig.evolve_iterations`."""
    return EvolveConfig(total_steps=5 * 32 * 100, num_envs=32, confirm_envs=32,
                        random_init=0, checkpoint_every=50, chunk_iterations=5,
                        emitter=EmitterConfig(pg_offspring=0, ga_offspring=5))


@dataclass(frozen=True)
class GrowthConfig:
    """One growth run. `seeds.init_policy` and `seeds.targets` are set per round; the
    network sizes are the first starting team's. The run's grid is `evolve.descriptors`:
    placement, targets and MAP-Elites use them, and the seeds are shaped toward them
    (whatever `seeds.descriptors` says)."""

    init_policies: tuple[str, ...] = ("builtin:2s3z",)
    rounds: int = 4
    # > 0: a round starts only if the longest round so far still fits in this run time
    budget_minutes: float = 0.0
    seeds_per_round: int = 4
    evolve_iterations: int = 60  # MAP-Elites iterations per round
    # A shaping target lies start + reach x k x (centre - start) on a cell's k-th attempt:
    # seeds fall short of their goals (docs/findings.md, "Growth: aiming further").
    reach: float = 3.0
    max_attempts: int = 2
    # Teams kept along each seed's training (qd_core.shaping.run_seeds): a seed passes
    # through cells on its way to its target, and the strong teams it passed count too.
    path_snapshots: int = 4
    # > 0: a cell whose own team wins at least this share of its placement battles, but
    # less than strong_win_rate, is a target too, reached by training that team toward its
    # own cell (qd_core.growth.choose_targets); such targets alternate with the neighbour
    # ones.
    consolidate_from: float = 0.0
    # A descriptor of the run's grid, or "": candidate cells higher on it are aimed at first
    # (the nearest first within one bin), so that growth heads for a style, such as a melee
    # flank, rather than around the whole frontier (qd_core.growth.choose_targets).
    aim_high: str = ""
    placement_envs: int = 128
    strong_win_rate: float = STRONG_WIN_RATE
    seed: int = 0
    seeds: SeedsConfig = field(default_factory=growth_seed_defaults)
    evolve: EvolveConfig = field(default_factory=growth_evolve_defaults)

    def __post_init__(self):  # JSON gives lists
        object.__setattr__(self, "init_policies", tuple(self.init_policies))

    def validate(self) -> None:
        from qd_core.descriptors import check_descriptors, resolve_shaping

        if not self.init_policies:
            raise ValueError("give at least one starting team (--init-policy)")
        for name in ("rounds", "seeds_per_round", "max_attempts", "placement_envs",
                     "evolve_iterations"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.path_snapshots < 0:
            raise ValueError(f"path_snapshots must be >= 0, got {self.path_snapshots}")
        if self.budget_minutes < 0:
            raise ValueError(f"budget_minutes must be >= 0 (0: none), got {self.budget_minutes}")
        if self.reach < 1:
            raise ValueError(f"reach must be >= 1 (1 aims at the cell centre), got {self.reach}")
        if not 0 <= self.consolidate_from <= 1:
            raise ValueError(f"consolidate_from is a win rate in [0, 1] (0: off), got "
                             f"{self.consolidate_from}")
        names = [d.name for d in self.evolve.descriptors]
        if self.aim_high and self.aim_high not in names:
            raise ValueError(f"aim_high must be one of the run's descriptors ({', '.join(names)})"
                             f" or empty, got {self.aim_high!r}")
        if not 0 <= self.strong_win_rate <= 1:
            raise ValueError(f"strong_win_rate is a win rate in [0, 1], got "
                             f"{self.strong_win_rate}")
        self.seeds.train.validate()
        check_descriptors(self.evolve.descriptors)
        if not self.seeds.weight > 0 or not self.seeds.spread_weight > 0:
            raise ValueError(f"the shaping weights must be positive (every seed is shaped on "
                             f"both descriptors), got weight {self.seeds.weight} and "
                             f"spread_weight {self.seeds.spread_weight}")
        resolve_shaping(self.seeds.shaping, self.evolve.descriptors)

    def evolve_config(self, round_index: int, max_steps: int) -> EvolveConfig:
        """Round `round_index`'s MAP-Elites: `evolve_iterations` long, its own seed."""
        per_iteration = self.evolve.env_steps_per_iteration(max_steps)
        return replace(self.evolve, total_steps=self.evolve_iterations * per_iteration,
                       seed=self.seed * 1000 + round_index)

    def with_options(self, seed_steps: int | None = None, shaping: str | None = None,
                     weight: float | None = None, spread_weight: float | None = None,
                     seed_learning_rate: float | None = None,
                     **changes) -> "GrowthConfig":
        """This config with fields replaced, `seed_steps` and `seed_learning_rate` as the
        shaping's length and learning rate, `shaping` as the seeds' shaping and `weight` /
        `spread_weight` as the weights of its terms on the first and the second descriptor."""
        cfg = replace(self, **changes)
        train = {k: v for k, v in dict(total_steps=seed_steps,
                                       learning_rate=seed_learning_rate).items()
                 if v is not None}
        if train:
            cfg = replace(cfg, seeds=replace(cfg.seeds, train=replace(cfg.seeds.train, **train)))
        seeds = {k: v for k, v in dict(shaping=shaping, weight=weight,
                                       spread_weight=spread_weight).items() if v is not None}
        return replace(cfg, seeds=replace(cfg.seeds, **seeds)) if seeds else cfg

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "GrowthConfig":
        d = dict(d)
        unknown = set(d) - {f.name for f in fields(cls)}
        if unknown:
            raise ValueError(f"unknown growth settings: {sorted(unknown)}")
        d.setdefault("path_snapshots", 0)  # a run recorded without the setting took none
        d.setdefault("consolidate_from", 0.0)  # ... and aimed at no team's own cell
        d.setdefault("aim_high", "")  # ... and at the whole frontier
        seeds = dict(d.pop("seeds"))
        seeds.setdefault("shaping", "step")  # ... and shaped every step
        seeds["train"] = PretrainConfig.from_dict(seeds["train"])
        return cls(seeds=SeedsConfig(**seeds), evolve=EvolveConfig.from_dict(d.pop("evolve")),
                   **d)
