"""The leaderboard's definition: its strategies, cycle sets and profiles, and each strategy's study.

Definition: ``studies/leaderboard.toml`` (:class:`Leaderboard`), one entry per learned strategy (a
config overlay under ``studies/configs/``). Cycle sets (:func:`board_cycles`): ``target`` (TDC1, TDC2),
``held_out`` (the first ``held_out`` ids of ``data/leaderboard_held_out.json``, CMAP trips outside the
pool, :mod:`workbench.data.held_out`) and ``certification`` (UDDS, HWFET, US06, WLTC class 3b).

Each learned strategy is one transfer study (:func:`strategy_definition`: 20 source cycles that exclude
the targets, init ``expert``, one cell per target or certification cycle and seed; its runner spec
:func:`strategy_spec`). The experts' sources are pool cycles; no evaluated cycle is among them (the
targets are excluded, the held-out cycles lie outside the pool, the certification cycles are another
dataset), which :func:`check_sources` asserts before anything runs. The held-out cycles are no study's
target: they are evaluated zero-shot (:mod:`workbench.studies.board_held_out`).
"""

from __future__ import annotations

import dataclasses
import math
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Literal

from workbench.baselines.dp import cache_key
from workbench.config import VECTORISED_ALGOS, ConfigError, from_mapping, read_file
from workbench.data import CERT_IDS, load_cycle, make_split
from workbench.data.held_out import load_held_out
from workbench.data.vehicles import VehicleError, read_vehicle, vehicle_hash
from workbench.paths import project_root, studies_dir
from workbench.studies.baselines import GRID, OBJECTIVE
from workbench.studies.context import RunSpec
from workbench.studies.definition import (
    PROFILES,
    StudyDefinition,
    parse_definition,
    resolve_target,
    study_pool,
)

CycleSet = Literal["target", "held_out", "certification"]
CYCLE_SETS: tuple[CycleSet, ...] = ("target", "held_out", "certification")
_KEY = re.compile(r"^[a-z0-9_]+$")


@dataclasses.dataclass(frozen=True)
class RowBudget:
    """A strategy's own budget in one profile: each field given replaces the profile's (an expert budget
    in steps or episodes replaces both of the profile's)."""

    expert_steps: int | None = None
    expert_episodes: int | None = None
    student_episodes: int | None = None


@dataclasses.dataclass(frozen=True)
class RowBudgets:
    quick: RowBudget = dataclasses.field(default_factory=RowBudget)
    paper: RowBudget = dataclasses.field(default_factory=RowBudget)


@dataclasses.dataclass(frozen=True)
class Strategy:
    """A learned strategy: a config overlay (relative to ``studies/``), optional ``--set`` values and
    optional budgets of its own per profile (``budget = { paper = { expert_steps = N } }``)."""

    key: str  # stable: it names the strategy's study (a new key trains again)
    name: str
    config: str
    causal: bool = True
    overrides: tuple[str, ...] = ()
    budget: RowBudgets = dataclasses.field(default_factory=RowBudgets)

    def row_budget(self, profile: str) -> RowBudget:
        own: RowBudget = getattr(self.budget, profile)
        return own

    def config_path(self) -> Path:
        path = Path(self.config)
        return path if path.is_absolute() else studies_dir() / path


@dataclasses.dataclass(frozen=True)
class BoardProfile:
    """Budgets of one profile and how many cycles of each set it evaluates."""

    seeds: int = 5
    expert_steps: int | None = None
    expert_episodes: int | None = None
    student_episodes: int = 100
    held_out: int = 10  # the first N ids of the held-out manifest
    certification: tuple[str, ...] = ("udds", "hwfet", "us06", "wltc3b")
    # The keys of the strategies this profile ranks (empty: every strategy of the board). The quick
    # profile previews the machinery with one strategy per learner kind instead of the whole board.
    strategies: tuple[str, ...] = ()
    # ``ppo.trainer`` of the PPO, TD3 and SAC rows when the command gives no ``--trainer`` (None: each
    # strategy's config). The paper profile says "vectorised", the trainer of its published snapshot.
    trainer: Literal["sb3", "vectorised"] | None = None


@dataclasses.dataclass(frozen=True)
class BoardProfiles:
    quick: BoardProfile = dataclasses.field(default_factory=BoardProfile)
    paper: BoardProfile = dataclasses.field(default_factory=BoardProfile)


@dataclasses.dataclass(frozen=True)
class Leaderboard:
    """``studies/leaderboard.toml``: the strategies, the cycle sets and the profiles."""

    title: str = "Leaderboard"
    n_source: int = 20
    targets: tuple[str, ...] = ("TDC1", "TDC2")
    held_out_file: str = "data/leaderboard_held_out.json"  # relative to the project root
    profiles: BoardProfiles = dataclasses.field(default_factory=BoardProfiles)
    strategies: tuple[Strategy, ...] = ()
    # The charge-sustaining verdicts' tolerance: a learned row sustains the charge when its mean final
    # SOC >= the initial SOC minus this (:class:`~workbench.studies.board_verdicts.ChargeRule`).
    charge_tolerance_soc: float = 0.01
    # The goal verdicts' threshold in gap_to_dp_pct (:mod:`workbench.studies.board_verdicts`): the
    # project's goal, "within 1 % of DP" on each target.
    goal_gap_pct: float = 1.0

    def profile(self, name: str) -> BoardProfile:
        if name not in PROFILES:
            raise ConfigError(f"leaderboard: unknown profile {name!r}; valid profiles are: quick, paper")
        prof: BoardProfile = getattr(self.profiles, name)
        return prof

    def for_profile(self, name: str) -> Leaderboard:
        """The board as profile ``name`` ranks it: only the strategies that profile names, if it names any."""
        keys = self.profile(name).strategies
        if not keys:
            return self
        return dataclasses.replace(self, strategies=tuple(s for s in self.strategies if s.key in keys))

    def only(self, keys: Sequence[str]) -> Leaderboard:
        """The board restricted to the strategies ``keys`` names (all of them when empty); an unknown key
        is an error naming it and the valid ones."""
        if not keys:
            return self
        valid = [s.key for s in self.strategies]
        unknown = [k for k in keys if k not in valid]
        if unknown:
            raise ConfigError(f"--only: {unknown} are not strategies of this board ({', '.join(valid)})")
        return dataclasses.replace(self, strategies=tuple(s for s in self.strategies if s.key in keys))

    def held_out_path(self) -> Path:
        path = Path(self.held_out_file)
        return path if path.is_absolute() else project_root() / path


def leaderboard_path() -> Path:
    """``studies/leaderboard.toml``."""
    return studies_dir() / "leaderboard.toml"


def load_leaderboard(path: Path | str | None = None) -> Leaderboard:
    """Parse and check the leaderboard file (default ``studies/leaderboard.toml``)."""
    p = Path(path) if path is not None else leaderboard_path()
    return parse_leaderboard(read_file(p), str(p))


def parse_leaderboard(data: dict[str, Any], where: str = "leaderboard") -> Leaderboard:
    """Build and check a leaderboard from a mapping; errors name the file, the field and the value."""
    rest = dict(data)
    raw = rest.pop("strategies", [])
    if not isinstance(raw, list) or not raw:
        raise ConfigError(f"{where}: strategies must be a non-empty array of tables ([[strategies]])")
    strategies = tuple(from_mapping(Strategy, s, f"{where}.strategies[{i}]") for i, s in enumerate(raw))
    board = dataclasses.replace(from_mapping(Leaderboard, rest, where), strategies=strategies)
    keys = [s.key for s in strategies]
    for i, s in enumerate(strategies):
        if not _KEY.match(s.key):
            raise ConfigError(f"{where}: strategies[{i}].key {s.key!r} must match [a-z0-9_]+")
        for name in PROFILES:
            own = s.row_budget(name)
            given = {k: v for k, v in dataclasses.asdict(own).items() if v is not None}
            if any(v < 1 for v in given.values()) or (
                own.expert_steps is not None and own.expert_episodes is not None
            ):
                raise ConfigError(
                    f"{where}: strategies[{i}].budget.{name} needs numbers >= 1 and at most one of "
                    f"expert_steps or expert_episodes (got {given})"
                )
        if not s.config_path().is_file():
            raise ConfigError(
                f"{where}: strategies[{i}].config {s.config!r} is not a file ({s.config_path()}); name a "
                "config file relative to studies/, e.g. configs/ppo_tuned.toml"
            )
    dupes = sorted({k for k in keys if keys.count(k) > 1})
    if dupes:
        raise ConfigError(f"{where}: strategies have duplicate keys {dupes}")
    for name in PROFILES:
        prof = board.profile(name)
        if prof.seeds < 1 or prof.student_episodes < 1 or prof.held_out < 0:
            raise ConfigError(
                f"{where}: profiles.{name} needs seeds >= 1, student_episodes >= 1 and held_out >= 0 "
                f"(got {prof.seeds}, {prof.student_episodes}, {prof.held_out})"
            )
        if (prof.expert_steps is None) == (prof.expert_episodes is None):
            raise ConfigError(
                f"{where}: profiles.{name} needs exactly one of expert_steps or expert_episodes"
            )
        unknown = [k for k in prof.strategies if k not in keys]
        if unknown:
            raise ConfigError(
                f"{where}: profiles.{name}.strategies {unknown} are not keys of [[strategies]] "
                f"({', '.join(keys)})"
            )
        bad = [c for c in prof.certification if c not in CERT_IDS]
        if bad:
            raise ConfigError(
                f"{where}: profiles.{name}.certification {bad} are not certification cycles "
                f"({', '.join(sorted(CERT_IDS))})"
            )
    if not board.targets:
        raise ConfigError(f"{where}: targets needs at least one cycle")
    tol = board.charge_tolerance_soc
    if not (math.isfinite(tol) and 0.0 <= tol < 1.0):
        raise ConfigError(f"{where}: charge_tolerance_soc must be a SOC difference in [0, 1), got {tol}")
    goal = board.goal_gap_pct
    if not (math.isfinite(goal) and goal > 0.0):
        raise ConfigError(f"{where}: goal_gap_pct must be a positive percentage, got {goal}")
    return board


def board_cycles(board: Leaderboard, profile: str) -> list[tuple[str, CycleSet]]:
    """The evaluated cycles of ``profile`` as (study target level, cycle set), in display order."""
    prof = board.profile(profile)
    held = load_held_out(board.held_out_path())
    if prof.held_out > len(held):
        raise ConfigError(
            f"leaderboard: profiles.{profile}.held_out = {prof.held_out} but {board.held_out_path()} "
            f"lists only {len(held)} cycles"
        )
    out: list[tuple[str, CycleSet]] = [(t, "target") for t in board.targets]
    out += [(c, "held_out") for c in held[: prof.held_out]]
    out += [(c, "certification") for c in prof.certification]
    return out


def held_out_levels(board: Leaderboard, profile: str) -> list[str]:
    """The held-out cycles of ``profile`` (evaluated zero-shot, never a study target)."""
    return [level for level, cycle_set in board_cycles(board, profile) if cycle_set == "held_out"]


def row_budget(board: Leaderboard, strategy: Strategy, profile: str) -> dict[str, int]:
    """The budget ``strategy`` trains with in ``profile``: the profile's, under the strategy's own."""
    prof = board.profile(profile)
    own = strategy.row_budget(profile)
    out = {"seeds": prof.seeds, "student_episodes": own.student_episodes or prof.student_episodes}
    if own.expert_steps is not None or own.expert_episodes is not None:
        expert = {"expert_steps": own.expert_steps, "expert_episodes": own.expert_episodes}
    else:
        expert = {"expert_steps": prof.expert_steps, "expert_episodes": prof.expert_episodes}
    out.update({k: v for k, v in expert.items() if v is not None})
    return out


def strategy_definition(
    board: Leaderboard,
    strategy: Strategy,
    profile: str,
    cycles: Sequence[str] | None = None,
    name: str | None = None,
) -> StudyDefinition:
    """The transfer study of one strategy: 20 SDC excluding the targets -> each target and certification
    cycle of ``profile`` (the held-out cycles are evaluated zero-shot,
    :func:`~workbench.studies.board_held_out.evaluate_held_out`), at :func:`row_budget`. ``cycles`` and
    ``name`` replace the transfer cells and the study's name (the budget screen's validation study,
    :mod:`workbench.studies.screens.budget`)."""
    if cycles is None:
        cycles = [level for level, cycle_set in board_cycles(board, profile) if cycle_set != "held_out"]

    def budget(prof: str) -> dict[str, Any]:
        return {**row_budget(board, strategy, prof), "config": str(strategy.config_path())}

    data = {
        "name": name or f"leaderboard_{strategy.key}",
        "title": f"Leaderboard: {strategy.name}",
        "kind": "transfer",
        "metric": "total_reward",
        "design": {
            "n_source": [board.n_source],
            "include_targets": [False],  # no evaluated cycle is a source
            "init": ["expert"],
            "target": list(cycles),
        },
        "profiles": {prof: budget(prof) for prof in PROFILES},
    }
    return parse_definition(data, f"leaderboard strategy {strategy.key!r}")


def strategy_spec(
    board: Leaderboard,
    strategy: Strategy,
    profile: str,
    storage_url: str | None = None,
    overrides: Sequence[str] = (),
    results_root: Path | None = None,
    trainer: str | None = None,
    vehicle: str | None = None,
) -> RunSpec:
    """The runner's spec of one strategy's study (its overrides under the command line's ``--set``).

    ``trainer`` (``--trainer``; None: the profile's, :attr:`BoardProfile.trainer`) sets ``ppo.trainer``
    of a strategy whose algorithm that trainer trains (:data:`~workbench.config.VECTORISED_ALGOS`: PPO,
    TD3 and SAC), under its overrides and ``--set``;
    a DP-clone strategy keeps its own learner, so one board-wide choice serves every row (``--set
    ppo.trainer=vectorised`` on a DP-clone row is refused by the config, naming both).

    ``vehicle`` (``--vehicle``, a name in ``data/vehicles/`` or a path) sets ``env.vehicle`` under
    ``--set``: the experts, students, baselines, DP yardstick and held-out rollouts all run on it. On
    another vehicle than the strategy's own the study is named ``<study>-<vehicle>-<hash>-<profile>``
    (:func:`vehicle_suffix`), so it never resumes a study of another vehicle."""
    defn = strategy_definition(board, strategy, profile)
    if trainer is None:
        trainer = board.profile(profile).trainer
    layered = (*strategy.overrides, *overrides)
    suffix = ""
    if vehicle is not None:
        own = RunSpec(defn, profile, overrides=layered).config().env.vehicle
        suffix = vehicle_suffix(vehicle, own)
        layered = (*strategy.overrides, f"env.vehicle={vehicle}", *overrides)
    name = f"{defn.name}{suffix}-{profile}"
    spec = RunSpec(
        definition=defn,
        profile=profile,
        storage_url=storage_url,
        overrides=layered,
        study_name=name if suffix else None,
        results_dir=None if results_root is None else str(results_root / name),
    )
    if trainer is None or spec.config().agent.algo not in VECTORISED_ALGOS:
        return spec
    pre = (*strategy.overrides, f"ppo.trainer={trainer}")
    rest = layered[len(strategy.overrides) :]
    return dataclasses.replace(spec, overrides=(*pre, *rest))


def vehicle_suffix(vehicle: str, own: str) -> str:
    """``""`` when ``vehicle`` is the strategy's own vehicle ``own`` (same name and content), else
    ``-<name>-<first 8 of its content hash>`` for the study's name; a bad vehicle is a
    :class:`ConfigError` naming ``--vehicle``."""
    try:
        vf = read_vehicle(vehicle)
        digest = vehicle_hash(vehicle)
        if vf.params.name == read_vehicle(own).params.name and digest == vehicle_hash(own):
            return ""
    except VehicleError as exc:
        raise ConfigError(f"--vehicle {vehicle!r}: {exc}") from None
    return f"-{vf.params.name}-{digest[:8]}"


def check_sources(board: Leaderboard, specs: Sequence[RunSpec], profile: str) -> None:
    """No evaluated cycle is a source of any expert, and every strategy has the baselines' vehicle.

    Raises :class:`ConfigError` naming the strategy (its study) and what is wrong.
    """
    evaluated = {level for level, _ in board_cycles(board, profile)}
    first_key: tuple[str, str] | None = None
    for spec in specs:
        cfg = spec.config()
        pool = study_pool(cfg)
        load_held_out(board.held_out_path(), pool)  # the held-out ids are outside this pool
        ids = {resolve_target(pool, c) for c in evaluated}
        for seed in range(spec.budget.seeds):
            split = make_split(pool, board.n_source, False, pool.targets, seed)
            shared = sorted(ids & set(split.source_ids))
            if shared:
                raise ConfigError(
                    f"{spec.name}: evaluated cycles {shared} are sources of the seed-{seed} expert"
                )
        cycle = load_cycle(resolve_target(pool, board.targets[0]), cfg.data.dataset)
        key = cache_key(cycle, cfg.env, GRID, OBJECTIVE)
        if first_key is None:
            first_key = (spec.name, key)
        elif key != first_key[1]:
            raise ConfigError(
                f"{spec.name}: its env config describes another vehicle than {first_key[0]}'s (the fields "
                "DP depends on differ), so one set of baselines cannot rank both; give every strategy "
                "the same vehicle and physical env fields"
            )


def checked_specs(
    board: Leaderboard,
    profile: str,
    storage_url: str | None,
    overrides: Sequence[str],
    results_root: Path | None,
    trainer: str | None = None,
    vehicle: str | None = None,
) -> list[RunSpec]:
    """Every strategy's study spec, checked by :func:`check_sources` (training and ranking alike)."""
    specs = [
        strategy_spec(board, s, profile, storage_url, overrides, results_root, trainer, vehicle)
        for s in board.strategies
    ]
    check_sources(board, specs, profile)
    return specs
