"""Write a tuned PPO configuration as a TOML file that ``--config`` accepts (checked by re-loading it)."""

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


def config_toml(ppo: PPOConfig, header: str) -> str:
    """A ``[ppo]`` section with every PPO field (the full, resolved section)."""
    lines = [f"# {line}" for line in header.splitlines()]
    lines.append("[ppo]")
    lines += [f"{k} = {_toml_value(v)}" for k, v in to_dict(ppo).items()]
    return "\n".join(lines) + "\n"


def write_best_config(cfg: WorkbenchConfig, best: dict[str, Any], path: Path) -> PPOConfig:
    """Write the best trial's PPO section on top of ``cfg.ppo``; returns the PPO config written."""
    ppo = replace(cfg.ppo, **{k: tuple(v) if isinstance(v, list) else v for k, v in best["best_ppo"].items()})
    header = (
        f"Best PPO config of the tuning study: trial {best['best_trial']}, validation value "
        f"{best['best_value']}\n(paper defaults, trial {best['defaults_trial']}: {best['defaults_value']}).\n"
        "Use: workbench study run NAME --config THIS_FILE"
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(config_toml(ppo, header))
    loaded = load_config(path)
    assert dataclasses.asdict(loaded.ppo) == dataclasses.asdict(ppo), "exported config does not round-trip"
    return ppo
