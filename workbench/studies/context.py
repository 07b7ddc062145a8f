"""What a trial function receives and returns, and the picklable spec a worker process is started with."""

from __future__ import annotations

import contextlib
import dataclasses
import importlib
import time
from collections.abc import Callable, Iterator
from typing import TYPE_CHECKING, Any

import optuna

from workbench.config import WorkbenchConfig, flatten, identifies, identity_name, load_config, neutral_keys
from workbench.data.vehicles import vehicle_identity
from workbench.studies.definition import Cell, Profile, StudyDefinition, definition_hash, level_str
from workbench.studies.migration import flat_hash
from workbench.studies.storage import storage_id
from workbench.tags import CONFIG_FILE, PROFILE, REFERENCE, RUN_CELL, SEED, STORAGE, STUDY, factor_tag

if TYPE_CHECKING:
    from workbench.baselines.suite import BaselineRun
    from workbench.cycles import Cycle


@dataclasses.dataclass(frozen=True)
class RunSpec:
    """Everything a worker needs to run a study's trials (picklable, for spawned processes)."""

    definition: StudyDefinition
    profile: str
    storage_url: str | None = None  # None: the default journal file
    config_path: str | None = None  # --config: replaces the profile's config file
    overrides: tuple[str, ...] = ()  # CLI --set, applied after the profile's overrides
    study_name: str | None = None  # None: <name>-<profile>
    trial_fn: str = "workbench.studies.trials:run_trial"  # "module:function" taking a TrialContext
    retry_failed: bool = False
    results_dir: str | None = None  # None: studies/results/<study name>
    # "module:function" taking (target cycle, config) and returning the baselines' runs of that target
    # (workbench.studies.baselines)
    baseline_fn: str = "workbench.studies.baselines:target_baselines"

    @property
    def name(self) -> str:
        return self.study_name or f"{self.definition.name}-{self.profile}"

    @property
    def budget(self) -> Profile:
        return self.definition.profile(self.profile)

    def config_file(self) -> str | None:
        """The config file used: ``--config`` if given, else the profile's ``config`` (None: defaults)."""
        if self.config_path is not None:
            return self.config_path
        path = self.budget.config_path()
        return None if path is None else str(path)

    def config(self) -> WorkbenchConfig:
        """The resolved config: defaults < config file (--config, else the profile's) < the profile's
        overrides < --set."""
        return load_config(self.config_file(), [*self.budget.overrides, *self.overrides])

    def identity(self) -> dict[str, Any]:
        """The flat ``section.key -> value`` config that decides the study's results (what
        :meth:`config_hash` hashes): no tracking, neutral or omitted-at-default keys, and the vehicle's
        content hash as ``env.vehicle_hash`` (:func:`~workbench.data.vehicles.vehicle_identity`)."""
        cfg = self.config()
        neutral = neutral_keys(cfg)
        flat = {
            identity_name(k): v
            for k, v in flatten(cfg).items()
            if not k.startswith("tracking.") and k not in neutral and identifies(k, v)
        }
        flat.update({f"env.{k}": v for k, v in vehicle_identity(cfg.env.vehicle).items()})
        return flat

    def config_hash(self) -> str:
        return flat_hash(self.identity())

    def definition_hash(self) -> str:
        return definition_hash(self.definition, self.profile)

    def load_trial_fn(self) -> Callable[[TrialContext], TrialOutcome]:
        fn: Callable[[TrialContext], TrialOutcome] = _load(self.trial_fn)
        return fn

    def load_baseline_fn(self) -> Callable[[Cycle, WorkbenchConfig], list[BaselineRun]]:
        fn: Callable[[Cycle, WorkbenchConfig], list[BaselineRun]] = _load(self.baseline_fn)
        return fn


def study_tags(spec: RunSpec) -> dict[str, str]:
    """The tags of every run a study's workers create: study, profile, storage id, config file."""
    return {
        STUDY: spec.definition.name,
        PROFILE: spec.profile,
        STORAGE: storage_id(spec.storage_url),
        CONFIG_FILE: spec.config_file() or "(defaults)",
    }


def cell_tags(spec: RunSpec, cell: Cell) -> dict[str, str]:
    """The tags of a grid cell's runs: its factor levels (``factor.<name>``), seed and cell key."""
    tags: dict[str, str] = {}
    for name, value in cell.levels:
        if name in spec.definition.factors():
            tags[factor_tag(name)] = level_str(value)
    tags[SEED] = str(cell.seed)
    tags[RUN_CELL] = cell.key
    return tags


def _load(name: str) -> Any:
    """The object ``module:attribute`` names."""
    module, _, attr = name.partition(":")
    return getattr(importlib.import_module(module), attr)


@dataclasses.dataclass(frozen=True)
class TrialOutcome:
    """A trial's objective value and metrics; ``failure_reason`` set = recorded as a failed trial."""

    value: float
    metrics: dict[str, float]
    failure_reason: str | None = None


@dataclasses.dataclass
class TrialContext:
    """One claimed trial: its cell (grid studies), Optuna trial, MLflow run and shared services."""

    spec: RunSpec
    cfg: WorkbenchConfig
    cell: Cell | None
    trial: optuna.Trial
    run_id: str  # the trial's MLflow run; agent runs nest under it
    tags: dict[str, str]  # tags for every agent run of this trial
    experts: optuna.Study  # the expert registry (see workbench.studies.experts)
    storage_key: str
    students: optuna.Study | None = None  # the student registry (see workbench.studies.students)
    timings: dict[str, float] = dataclasses.field(default_factory=dict)
    info: dict[str, Any] = dataclasses.field(default_factory=dict)  # extra user attrs (e.g. expert run id)

    @contextlib.contextmanager
    def timed(self, what: str) -> Iterator[None]:
        """Add the block's wall-clock seconds to ``timings[what]`` (expert_s, student_s, eval_s, ...)."""
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.timings[what] = self.timings.get(what, 0.0) + time.perf_counter() - t0

    def report(self, value: float, step: int) -> None:
        """Report an intermediate objective value; raises :class:`optuna.TrialPruned` when pruned.

        The paper-defaults reference trial is never pruned: it is what the best trial is compared
        with, and whether it gets pruned would depend on which trials other workers finished first.
        """
        self.trial.report(value, step)
        if REFERENCE in self.trial.user_attrs:
            return
        if self.trial.should_prune():
            raise optuna.TrialPruned(f"pruned at step {step} (value {value:.4g})")
