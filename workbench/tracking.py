"""MLflow tracking and provenance: every run records what produced it.

Conventions (documented in the README): runs live in a local SQLite store (``sqlite:///mlflow.db`` at
the project root, no server needed) with artifacts under ``mlartifacts/``. Tags: ``workbench.role``
(``expert``, ``student``, ``scratch``, ``baseline``, ``study``, ``trial``), ``workbench.study``,
``workbench.profile``, ``workbench.seed``, ``workbench.cycle``, ``workbench.split_id``, one
``factor.<name>`` tag per study factor level, and for study runs ``workbench.cell`` (the grid cell),
``workbench.trial``, ``workbench.claim`` (the Optuna trial owning the run) and ``workbench.storage``
(see :mod:`workbench.agents` and :mod:`workbench.studies.mlruns` for the full convention). Params
hold the flattened config, the split's cycle ids and hash, the data hash, the git sha, package versions,
the CPU model and core count of the machine that ran it, and the seed (see :func:`provenance`).

The store is ``$MLFLOW_TRACKING_URI`` when set, unless a config file or ``--set tracking.mlflow_uri=...``
names another (:mod:`workbench.config`). Credentials never reach it: every string of a provenance record
and every param made from one is masked (``user:***@host``, :mod:`workbench.redact`).

A tracking server is waited for (:func:`wait_for_server`, installed by :func:`setup_mlflow`): every HTTP
request MLflow makes (runs, metrics, artifacts) that fails because the server is unreachable is retried
for ``tracking.service_wait_s`` with one line on stderr when the wait starts and one when the server is
back (:mod:`workbench.outage`), instead of MLflow's silent retries of about four minutes.
"""

from __future__ import annotations

import json
import os
import platform
import sys
from collections.abc import Callable, Mapping, Sequence
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

from workbench import outage
from workbench.paths import git_sha, project_root
from workbench.redact import mask_text, mask_values

TRACKING_SERVICE = "tracking server"
TRACKING_CHECK = (
    "check that the MLflow server runs at that address and is reachable from the host running the command "
    "(tracking.mlflow_uri, $MLFLOW_TRACKING_URI)"
)

TRACKED_PACKAGES = (
    "workbench",
    "numpy",
    "torch",
    "stable-baselines3",
    "gymnasium",
    "optuna",
    "mlflow",
    "polars",
    "plotly",
)


def package_versions() -> dict[str, str]:
    """Versions of the packages that decide a result."""
    out: dict[str, str] = {"python": platform.python_version()}
    for name in TRACKED_PACKAGES:
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            out[name] = "absent"
    return out


def cpu_info() -> dict[str, Any]:
    """The CPU model (``model name`` of ``/proc/cpuinfo``, else :func:`platform.processor`) and the
    logical core count, so a published wall-clock names the machine it was measured on."""
    model = ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            if key.strip() in ("model name", "Model", "Hardware") and value.strip():
                model = value.strip()
                break
    except OSError:
        pass
    return {
        "model": model or platform.processor() or platform.machine() or "unknown",
        "cores": os.cpu_count(),
    }


def command_line(argv: Sequence[str] | None = None, orig_argv: Sequence[str] | None = None) -> str:
    """The command as typed, without the paths of the checkout or the environment: ``python -m MODULE``
    for a module run, the script's name for a console script (``workbench ...``), a script path
    relative to the checkout."""
    args = list(sys.argv if argv is None else argv)
    orig = list(sys.orig_argv if orig_argv is None else orig_argv)
    if not args:
        return ""
    if "-m" in orig[1:-1]:
        head = f"python -m {orig[orig.index('-m', 1) + 1]}"
    else:
        path = Path(args[0])
        try:
            head = str(path.resolve().relative_to(project_root()))
        except (ValueError, OSError):
            head = path.name if path.is_absolute() else args[0]
        if path.parent.name == "bin":  # a console script of the environment
            head = path.name
    return " ".join([head, *args[1:]])


def provenance(
    config: Mapping[str, Any] | None = None,
    seed: int | None = None,
    data_hash: str | None = None,
    split: Mapping[str, Any] | None = None,
    extra: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """The provenance record of one run: config, split, data hash, git sha, versions, CPU, seed, command.

    Every string in it is masked (:func:`workbench.redact.mask_values`): the config's tracking URI and
    the command line (``--storage postgresql://user:pw@...``) are logged as ``user:***@...``.
    """
    record: dict[str, Any] = {
        "git_sha": git_sha() or "unknown",
        "versions": package_versions(),
        "command": command_line(),
        "platform": platform.platform(),
        "cpu": cpu_info(),
        "seed": seed,
        "data_hash": data_hash,
        "split": dict(split) if split is not None else None,
        "config": dict(config) if config is not None else None,
    }
    if extra:
        record.update(extra)
    masked: dict[str, Any] = mask_values(record)
    return masked


def provenance_params(record: Mapping[str, Any]) -> dict[str, str]:
    """Flatten a provenance record into MLflow params (strings, masked, at most 6000 characters each)."""
    params: dict[str, str] = {"git_sha": str(record.get("git_sha")), "seed": str(record.get("seed"))}
    params["data_hash"] = str(record.get("data_hash"))
    cpu = record.get("cpu") or {}
    if cpu:
        params["cpu_model"] = str(cpu.get("model"))
        params["cpu_cores"] = str(cpu.get("cores"))
    for name, ver in (record.get("versions") or {}).items():
        params[f"version.{name}"] = ver
    split = record.get("split") or {}
    for key, value in split.items():
        text = ",".join(map(str, value)) if isinstance(value, (list, tuple)) else str(value)
        params[f"split.{key}"] = text
    config = record.get("config") or {}
    for key, value in _flat(config).items():
        params[f"cfg.{key}"] = str(value)
    return {k: mask_text(v)[:6000] for k, v in params.items()}


def _flat(data: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in data.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            out.update(_flat(value, f"{name}."))
        elif isinstance(value, (list, tuple)):
            out[name] = ",".join(map(str, value))
        else:
            out[name] = value
    return out


def resolve_tracking_uri(uri: str) -> str:
    """Make a relative ``sqlite:///file.db`` URI absolute under the project root (cwd-independent)."""
    prefix = "sqlite:///"
    if uri.startswith(prefix) and not uri.startswith(prefix + "/"):
        return prefix + str(project_root() / uri[len(prefix) :])
    return uri


def artifact_root_for(uri: str) -> str | None:
    """Artifact root next to a SQLite store (``mlartifacts/`` beside the .db file); None for a tracking
    server, which decides (``mlflow-artifacts:/`` when it runs with ``--serve-artifacts``)."""
    if uri.startswith(("http://", "https://")):
        return None
    prefix = "sqlite:///"
    if uri.startswith(prefix):
        db = Path(uri[len(prefix) - 1 :]) if uri.startswith(prefix + "/") else project_root() / uri[10:]
        return (db.parent / "mlartifacts").resolve().as_uri()
    return (project_root() / "mlartifacts").resolve().as_uri()


def quiet_mlflow() -> None:
    """No artifact progress bars on the terminal (they flood logs of studies and figure builds)."""
    os.environ.setdefault("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")


def is_http_outage(exc: BaseException) -> bool:
    """Whether an HTTP request failed because the server is unreachable: no connection, a timeout, or
    only transient answers (5xx, 429) until MLflow's retries ran out; not an answer such as 404."""
    import requests

    errors = requests.exceptions
    unreachable = (errors.ConnectionError, errors.Timeout, errors.RetryError)
    return any(isinstance(e, unreachable) for e in outage.chain(exc))


def _server_of(url: str) -> str:
    parts = urlsplit(url)
    return f"{parts.scheme}://{parts.netloc}" if parts.scheme and parts.netloc else url


def wait_for_server() -> None:
    """Make every HTTP request of MLflow wait for an unreachable server (see the module docstring).

    MLflow sends each request through ``_get_http_response_with_retries`` of
    :mod:`mlflow.utils.request_utils` (also bound in :mod:`mlflow.utils.rest_utils`); both names are
    replaced, once per process, by a wrapper that makes one attempt at a time (MLflow's own retries
    off) inside :func:`workbench.outage.call`.
    """
    from mlflow.utils import request_utils, rest_utils

    original: Callable[..., Any] = request_utils._get_http_response_with_retries
    if getattr(original, "workbench_waits", False):
        return

    def waiting(
        method: str,
        url: str,
        max_retries: int,
        backoff_factor: float,
        backoff_jitter: float,
        retry_codes: Any,
        *args: Any,
        **kwargs: Any,
    ) -> Any:
        def once() -> Any:
            return original(method, url, 0, backoff_factor, backoff_jitter, retry_codes, *args, **kwargs)

        return outage.call(TRACKING_SERVICE, _server_of(url), once, is_http_outage, TRACKING_CHECK)

    waiting.workbench_waits = True  # type: ignore[attr-defined]
    request_utils._get_http_response_with_retries = waiting
    rest_utils._get_http_response_with_retries = waiting  # type: ignore[attr-defined]


def setup_mlflow(uri: str, experiment: str) -> str:
    """Point MLflow at ``uri`` and return the id of ``experiment`` (created with the artifact root of
    :func:`artifact_root_for`; another machine may create it at the same moment)."""
    import mlflow

    quiet_mlflow()
    wait_for_server()
    resolved = resolve_tracking_uri(uri)
    # mlflow.set_tracking_uri also exports MLFLOW_TRACKING_URI into os.environ (for subprocesses); the
    # workbench reads that variable as a config layer (workbench.config.ENV_VARS), so a store chosen by
    # a config file or --set would turn into an "environment" value for every later config load of the
    # process and its workers. Keep the environment as the user set it.
    before = os.environ.get("MLFLOW_TRACKING_URI")
    mlflow.set_tracking_uri(resolved)
    if before is None:
        os.environ.pop("MLFLOW_TRACKING_URI", None)
    else:
        os.environ["MLFLOW_TRACKING_URI"] = before
    client = mlflow.MlflowClient(resolved)
    exp = client.get_experiment_by_name(experiment)
    if exp is None:
        try:
            exp_id = str(client.create_experiment(experiment, artifact_location=artifact_root_for(resolved)))
        except mlflow.exceptions.MlflowException as exc:
            exp = client.get_experiment_by_name(experiment)
            if exc.error_code != "RESOURCE_ALREADY_EXISTS" or exp is None:
                raise
            exp_id = str(exp.experiment_id)
    else:
        exp_id = str(exp.experiment_id)
    mlflow.set_experiment(experiment_id=exp_id)
    return exp_id


def log_provenance(record: Mapping[str, Any]) -> None:
    """Log a provenance record to the active MLflow run: params plus ``provenance.json`` (masked)."""
    import mlflow

    mlflow.log_params(provenance_params(record))
    mlflow.log_text(json.dumps(mask_values(record), indent=2, default=str), "provenance.json")
