"""Study definitions: the typed schema of ``studies/<name>.toml`` and the grid of cells it spans.

A definition names the experimental conditions (``[design]``: every key is a list of levels; a key with
more than one level is a *factor*), the seeds, the target cycles, the claims of the paper to test and two
budget profiles (``[profiles.quick]``, ``[profiles.paper]``). ``kind = "transfer"`` studies train an
expert on a source split and transfer it to a target cycle (one cell per design point x seed);
``kind = "tune"`` studies search PPO hyperparameters with TPE (``[tune]``). Unknown keys are errors that
name the valid ones, exactly as in :mod:`workbench.config`.
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any, Literal, get_args, get_type_hints

from workbench.config import ConfigError, EnvConfig, WorkbenchConfig, from_mapping, read_file
from workbench.data import Pool, load_pool
from workbench.data.vehicles import VehicleError, vehicle_hash, vehicle_path
from workbench.paths import project_root, studies_dir

STUDY_NAMES = (
    "source_count",
    "target_inclusion",
    "transfer_vs_scratch",
    "cross_vehicle",
    "clone_transfer",
    "cross_vehicle_clone",
    "tune_ppo",
)
PROFILES = ("quick", "paper")
# "expert"/"hidden"/"scratch": the paper's inits, the config's learner. A DP-clone study's own levels (its
# config has agent.algo = "dp-clone"; workbench.studies.trials.cell_work): "clone-zero-shot", the
# expert's clone evaluated on the target with no RL; "clone-fine-tune", PPO from the clone's weights for
# the student episodes (clone.fine_tune = "ppo"); "ppo-scratch", PPO from random (agent.algo = "ppo"),
# the reference. Both clone levels of a seed share one expert.
Init = Literal["expert", "scratch", "hidden", "clone-zero-shot", "clone-fine-tune", "ppo-scratch"]
SCRATCH_INITS = ("scratch", "ppo-scratch")  # the inits that train no expert
CLONE_INITS = ("clone-zero-shot", "clone-fine-tune")


@dataclasses.dataclass(frozen=True)
class Design:
    """The conditions of a transfer study; each field lists its levels (one level = held fixed)."""

    n_source: tuple[int, ...] = (20,)
    include_targets: tuple[bool, ...] = (True,)
    init: tuple[Init, ...] = ("expert",)
    target: tuple[str, ...] = ("TDC1", "TDC2")  # TDC1/TDC2 name the pool's targets; other ids are used as is
    # Vehicles (names in data/vehicles/ or paths) the expert trains on and the student learns on. Empty:
    # the config's env.vehicle for both, and no level of the cells (a study without them keeps its cell
    # keys and hashes). A scratch cell has no source vehicle (:func:`cells`).
    source_vehicle: tuple[str, ...] = ()
    target_vehicle: tuple[str, ...] = ()


VEHICLE_KEYS = ("source_vehicle", "target_vehicle")
# A factor derived from the vehicles of a cross-vehicle cell, for claims (:func:`vehicle_source`).
VEHICLE_SOURCE = "vehicle_source"
VEHICLE_SOURCE_LEVELS = ("same", "other", "scratch")


def design_keys(design: Design) -> tuple[str, ...]:
    """The design keys that are levels of the cells: every key but an empty vehicle key."""
    return tuple(
        f.name for f in dataclasses.fields(Design) if f.name not in VEHICLE_KEYS or getattr(design, f.name)
    )


def vehicle_source(params: dict[str, Any]) -> str | None:
    """``same``/``other``: the cell's expert trained on its target vehicle or on another; ``scratch``: no
    expert; None for a study without vehicle levels."""
    if "target_vehicle" not in params:
        return None
    if params.get("init") in SCRATCH_INITS:
        return "scratch"
    return "same" if params.get("source_vehicle") == params["target_vehicle"] else "other"


@dataclasses.dataclass(frozen=True)
class Claim:
    """One of the paper's conclusions, tested per target: ``levels[0]`` better than ``levels[1]`` ...

    "Better" is a higher ``metric`` (or a lower one with ``better = "lower"``, e.g. fuel).
    ``relation = "greater"`` is a one-sided Welch test of each adjacent pair; ``"not_less"`` states
    ``a >= b`` and is *contradicted* when ``b > a`` is significant (it cannot be proven by a test).
    """

    statement: str
    metric: str
    factor: str
    levels: tuple[str, ...]
    relation: Literal["greater", "not_less"] = "greater"
    better: Literal["higher", "lower"] = "higher"


@dataclasses.dataclass(frozen=True)
class Profile:
    """Budgets of one profile. The expert budget is ``expert_steps`` or ``expert_episodes`` (one of them)."""

    seeds: int = 5
    expert_steps: int | None = None
    expert_episodes: int | None = None
    student_episodes: int = 100
    n_trials: int = 0  # tune studies: the number of TPE trials (the paper defaults are trial 0)
    # A config file (relative to ``studies/``, or absolute) read by the strict loader; the CLI's
    # --config replaces it. None: the paper's defaults. The committed paper studies name
    # configs/ppo_tuned.toml: the paper's PPO diverges or fills the battery with this model.
    config: str | None = None
    overrides: tuple[str, ...] = ()  # config overrides section.key=value applied under the CLI's --set

    def config_path(self) -> Path | None:
        """The profile's config file as a path (``studies/``-relative names resolved), or None."""
        if self.config is None:
            return None
        path = Path(self.config)
        return path if path.is_absolute() else studies_dir() / path


@dataclasses.dataclass(frozen=True)
class Profiles:
    quick: Profile = dataclasses.field(default_factory=Profile)
    paper: Profile = dataclasses.field(default_factory=Profile)


@dataclasses.dataclass(frozen=True)
class SearchSpace:
    """Ranges of the TPE search; ``log`` ranges are sampled uniformly in log space (see tuning.py)."""

    learning_rate: tuple[float, ...] = (1e-5, 3e-2)  # log
    one_minus_gamma: tuple[float, ...] = (0.001, 0.2)  # log; gamma = 1 - value
    n_steps: tuple[int, ...] = (128, 256, 512, 1024, 2048)
    batch_size: tuple[int, ...] = (32, 64, 128, 256)
    n_epochs: tuple[int, ...] = (3, 20)  # int range
    gae_lambda: tuple[float, ...] = (0.8, 0.99)
    clip_range: tuple[float, ...] = (0.1, 0.4)
    ent_coef: tuple[float, ...] = (1e-5, 0.05)  # log
    net_arch: tuple[str, ...] = ("32x32", "64x64", "128x128", "256x256")
    charge_value_g_per_soc: tuple[float, ...] = (0.0, 300.0)  # linear; 0 is eq. (7) unshaped
    action_map: tuple[str, ...] = ("linear", "on-off")


@dataclasses.dataclass(frozen=True)
class Tune:
    """The tuning task: train on ``n_source`` non-target cycles, score on ``n_validation`` held-out ones."""

    n_source: int = 10
    n_validation: int = 5
    split_seed: int = 0
    metric: str = "total_reward"
    space: SearchSpace = dataclasses.field(default_factory=SearchSpace)


@dataclasses.dataclass(frozen=True)
class StudyDefinition:
    """One study file: what is compared, how often, with which budgets, and which claims are tested."""

    name: str
    title: str = ""
    kind: Literal["transfer", "tune"] = "transfer"
    metric: str = "total_reward"  # the trial's Optuna value (maximised)
    split_seed: int | None = None  # None: the source split is drawn with the trial's seed
    design: Design = dataclasses.field(default_factory=Design)
    claims: tuple[Claim, ...] = ()
    profiles: Profiles = dataclasses.field(default_factory=Profiles)
    tune: Tune = dataclasses.field(default_factory=Tune)

    def profile(self, name: str) -> Profile:
        """The budgets of profile ``name`` (``quick`` or ``paper``)."""
        if name not in PROFILES:
            raise ConfigError(
                f"study {self.name}: unknown profile {name!r}; valid profiles are: quick, paper"
            )
        prof: Profile = getattr(self.profiles, name)
        return prof

    def factors(self) -> tuple[str, ...]:
        """Design keys with more than one level, in declaration order."""
        return tuple(n for n in design_keys(self.design) if len(getattr(self.design, n)) > 1)

    def claim_factors(self) -> tuple[str, ...]:
        """The keys a claim may test: the design keys, and with target vehicles :data:`VEHICLE_SOURCE`."""
        keys = design_keys(self.design)
        return (*keys, VEHICLE_SOURCE) if "target_vehicle" in keys else keys


@dataclasses.dataclass(frozen=True)
class Cell:
    """One grid point: a value for every design key and a seed. ``key`` identifies it in the storage."""

    levels: tuple[tuple[str, Any], ...]
    seed: int

    @property
    def params(self) -> dict[str, Any]:
        return dict(self.levels)

    @property
    def key(self) -> str:
        parts = [f"{k}={level_str(v)}" for k, v in self.levels]
        return ",".join([*parts, f"seed={self.seed}"])


def level_str(value: Any) -> str:
    """Canonical text of a level (``true``/``false`` for booleans), as in tags and claims."""
    if isinstance(value, bool):
        return "true" if value else "false"
    return str(value)


def expert_group(cell: Cell) -> tuple[Any, ...]:
    """Cells of one group need the same expert (same source split and seed); scratch cells need none."""
    p = cell.params
    if p["init"] in SCRATCH_INITS:
        return ("scratch", cell.key)
    return (p["n_source"], p["include_targets"], cell.seed, p.get("source_vehicle"))


def cells(defn: StudyDefinition, profile: Profile) -> list[Cell]:
    """Every cell of a transfer study's grid (design levels x seeds ``0..seeds-1``) in claim order.

    The order is round-robin over expert groups: first one cell of every group, then the second, ...
    so that workers starting together train different experts instead of waiting for the same one,
    and later cells find their expert cached. The order is stable (resumes enqueue the same way).
    A scratch cell has no ``source_vehicle`` level: it trains no expert, so one cell per target vehicle,
    target and seed (not one copy per source vehicle, which would count one result several times).
    """
    if defn.kind != "transfer":
        raise ConfigError(f"study {defn.name}: only transfer studies have a grid (kind = {defn.kind!r})")
    names = list(design_keys(defn.design))
    values = [getattr(defn.design, n) for n in names]
    groups: dict[tuple[Any, ...], list[Cell]] = {}
    seen: set[str] = set()
    for seed in range(profile.seeds):
        for combo in itertools.product(*values):
            levels = tuple(zip(names, combo, strict=True))
            if dict(levels)["init"] in SCRATCH_INITS:
                levels = tuple((k, v) for k, v in levels if k != "source_vehicle")
            cell = Cell(levels, seed)
            if cell.key in seen:
                continue
            seen.add(cell.key)
            groups.setdefault(expert_group(cell), []).append(cell)
    rounds = itertools.zip_longest(*groups.values())
    return [cell for batch in rounds for cell in batch if cell is not None]


def _check(defn: StudyDefinition, where: str) -> StudyDefinition:
    """Cross-field checks that a schema cannot express; errors name the file and the fix."""
    for name in PROFILES:
        prof: Profile = getattr(defn.profiles, name)
        if prof.seeds < 1:
            raise ConfigError(f"{where}: profiles.{name}.seeds must be >= 1, got {prof.seeds}")
        if defn.kind == "transfer":
            if (prof.expert_steps is None) == (prof.expert_episodes is None):
                raise ConfigError(
                    f"{where}: profiles.{name} needs exactly one of expert_steps or expert_episodes"
                )
            if prof.student_episodes < 1:
                raise ConfigError(f"{where}: profiles.{name}.student_episodes must be >= 1")
        elif prof.n_trials < 1:
            raise ConfigError(f"{where}: profiles.{name}.n_trials must be >= 1 for a tune study")
        cfg_path = prof.config_path()
        if cfg_path is not None and not cfg_path.is_file():
            raise ConfigError(
                f"{where}: profiles.{name}.config {prof.config!r} is not a file ({cfg_path}); "
                "name a config file relative to studies/, e.g. configs/ppo_tuned.toml"
            )
    space = defn.tune.space
    maps = get_args(get_type_hints(EnvConfig)["action_map"])
    bad_maps = [m for m in space.action_map if m not in maps]
    if bad_maps or not space.action_map:
        raise ConfigError(
            f"{where}: tune.space.action_map {list(space.action_map)} must name some of: {', '.join(maps)}"
        )
    low_high = space.charge_value_g_per_soc
    if len(low_high) != 2 or not 0.0 <= low_high[0] <= low_high[1]:
        raise ConfigError(
            f"{where}: tune.space.charge_value_g_per_soc {list(low_high)} must be [low, high] with "
            "0 <= low <= high"
        )
    for field in dataclasses.fields(Design):
        if not getattr(defn.design, field.name) and field.name not in VEHICLE_KEYS:
            raise ConfigError(f"{where}: design.{field.name} needs at least one level")
    if bool(defn.design.source_vehicle) != bool(defn.design.target_vehicle):
        raise ConfigError(
            f"{where}: design.source_vehicle and design.target_vehicle go together (both or neither); got "
            f"source_vehicle = {list(defn.design.source_vehicle)}, target_vehicle = "
            f"{list(defn.design.target_vehicle)}"
        )
    for key in VEHICLE_KEYS:
        for name in getattr(defn.design, key):
            try:
                vehicle_path(name)
            except VehicleError as exc:
                raise ConfigError(f"{where}: design.{key} {name!r}: {exc}") from None
    for i, claim in enumerate(defn.claims):
        if claim.factor not in defn.claim_factors():
            valid = ", ".join(defn.claim_factors())
            raise ConfigError(f"{where}: claims[{i}].factor {claim.factor!r} is not a design key ({valid})")
        if claim.factor == VEHICLE_SOURCE:
            levels: tuple[Any, ...] = VEHICLE_SOURCE_LEVELS
        else:
            levels = getattr(defn.design, claim.factor)
        known = {level_str(v) for v in levels}
        bad = [lv for lv in claim.levels if lv not in known]
        if bad or len(claim.levels) < 2:
            raise ConfigError(
                f"{where}: claims[{i}].levels {list(claim.levels)} must be >= 2 of the levels of "
                f"design.{claim.factor}: {sorted(known)}"
            )
    return defn


def study_pool(cfg: WorkbenchConfig) -> Pool:
    """The pool of ``cfg.data.pool_manifest`` (a relative path is under the project root)."""
    path = Path(cfg.data.pool_manifest)
    return load_pool(path if path.is_absolute() else project_root() / path)


def evaluated_targets(defn: StudyDefinition) -> list[tuple[str, str | None]]:
    """The (target cycle level, target vehicle) pairs a study's claims and baselines are given for; the
    vehicle is None in a study without ``design.target_vehicle`` (the config's vehicle)."""
    vehicles: tuple[str | None, ...] = defn.design.target_vehicle or (None,)
    return [(str(t), v) for v in vehicles for t in defn.design.target]


def target_label(target: str, vehicle: str | None) -> str:
    """The name of an evaluated target in verdicts and baseline records: ``TDC1``, or ``paper/TDC1`` on a
    target vehicle (a slash, as MLflow metric names allow it)."""
    return target if vehicle is None else f"{vehicle}/{target}"


def resolve_target(pool: Pool, name: str) -> str:
    """``TDC1``/``TDC2`` name the pool's targets; any other name is a cycle id."""
    aliases = {f"TDC{i + 1}": t for i, t in enumerate(pool.targets)}
    return str(aliases.get(name, name))


# TOML files in studies/ that are not study definitions, with what reads them instead.
NOT_STUDIES = {"leaderboard": "it lists the leaderboard's strategies; run `workbench leaderboard`"}


def definition_path(name: str) -> Path:
    """``studies/<name>.toml``."""
    return studies_dir() / f"{name}.toml"


def load_definition(name_or_path: str | Path) -> StudyDefinition:
    """Parse a study file (by study name or path); unknown keys and wrong types are errors."""
    path = Path(name_or_path)
    if path.suffix != ".toml":
        if str(name_or_path) in NOT_STUDIES:
            raise ConfigError(
                f"studies/{name_or_path}.toml is not a study definition: {NOT_STUDIES[str(name_or_path)]}"
            )
        path = definition_path(str(name_or_path))
        if not path.exists():
            known = sorted(p.stem for p in studies_dir().glob("*.toml") if p.stem not in NOT_STUDIES)
            raise ConfigError(f"unknown study {name_or_path!r}; defined studies are: {', '.join(known)}")
    return parse_definition(read_file(path), str(path))


def parse_definition(data: dict[str, Any], where: str = "study") -> StudyDefinition:
    """Build and check a definition from a mapping (the parsed TOML)."""
    rest = dict(data)
    claims = rest.pop("claims", [])
    # ``[[claims]]`` is an array of tables, which the generic loader does not parse: one table each.
    if not isinstance(claims, list):
        raise ConfigError(f"{where}: claims must be an array of tables ([[claims]])")
    parsed = tuple(from_mapping(Claim, c, f"{where}.claims[{i}]") for i, c in enumerate(claims))
    defn = dataclasses.replace(from_mapping(StudyDefinition, rest, where), claims=parsed)
    return _check(defn, where)


def definition_hash(defn: StudyDefinition, profile: str) -> str:
    """Short hash of the parts of a definition that decide the grid and budgets of one profile."""
    design = dataclasses.asdict(defn.design)
    for key in VEHICLE_KEYS:  # empty: no level, and the hash of a study from before these keys
        if not design[key]:
            del design[key]
    vehicles = sorted({v for key in VEHICLE_KEYS for v in getattr(defn.design, key)})
    payload: dict[str, Any] = {
        "design": design,
        "profile": dataclasses.asdict(defn.profile(profile)),
        "tune": dataclasses.asdict(defn.tune),
        "split_seed": defn.split_seed,
        "kind": defn.kind,
    }
    if vehicles:  # a vehicle's content decides its cells' results as its name does
        payload["vehicle_hashes"] = {v: vehicle_hash(v) for v in vehicles}
    return hashlib.sha256(json.dumps(payload, sort_keys=True, default=str).encode()).hexdigest()[:12]


def iter_definitions() -> Iterator[StudyDefinition]:
    """The committed study definitions (:data:`STUDY_NAMES`)."""
    for name in STUDY_NAMES:
        yield load_definition(name)
