"""Write a tuned configuration as a TOML file that ``--config`` accepts (checked by re-loading it).

The file holds the full, resolved ``[ppo]`` section and, under ``[env]``, only the env fields the tuning
searched (``action_map``): the vehicle itself is never tuned, so the file leaves it at the defaults.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

from workbench.config import PPOConfig, WorkbenchConfig, load_config, replace, to_dict


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, float):
        return repr(value)
    return str(value)


def config_toml(ppo: PPOConfig, env: dict[str, Any], header: str) -> str:
    """A ``[ppo]`` section with every PPO field (the full, resolved section) and an ``[env]`` with ``env``."""
    lines = [f"# {line}" for line in header.splitlines()]
    lines.append("[ppo]")
    lines += [f"{k} = {_toml_value(v)}" for k, v in to_dict(ppo).items()]
    if env:
        lines += ["", "[env]"]
        lines += [f"{k} = {_toml_value(v)}" for k, v in env.items()]
    return "\n".join(lines) + "\n"


def write_best_config(cfg: WorkbenchConfig, best: dict[str, Any], path: Path) -> WorkbenchConfig:
    """Write the best trial's PPO section (and searched env fields) on top of ``cfg``; returns the file
    loaded back, after checking that it holds what was written."""
    ppo = replace(cfg.ppo, **{k: tuple(v) if isinstance(v, list) else v for k, v in best["best_ppo"].items()})
    env = replace(cfg.env, **best["best_env"])
    env_fields = {k: getattr(env, k) for k in best["best_env"]}
    header = (
        f"Best PPO config of the tuning study: trial {best['best_trial']}, validation value "
        f"{best['best_value']}\n(paper defaults, trial {best['defaults_trial']}: {best['defaults_value']}).\n"
        "Use: workbench study run NAME --config THIS_FILE"
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(config_toml(ppo, env_fields, header))
    loaded = load_config(path)
    same = dataclasses.asdict(loaded.ppo) == dataclasses.asdict(ppo)
    if not same or any(getattr(loaded.env, k) != v for k, v in env_fields.items()):
        raise RuntimeError(f"{path}: the exported config does not load back as written")
    return loaded
