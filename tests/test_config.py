"""The configuration schema: precedence, strict keys, typed values."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest

from workbench.config import ConfigError, PPOConfig, TrackingConfig, flatten, load_config, replace, resolve


def test_defaults_are_the_papers() -> None:
    cfg = load_config()
    assert cfg.ppo.gamma == 0.9
    assert cfg.ppo.learning_rate == 0.01
    assert cfg.ppo.n_steps == 512
    assert cfg.ppo.batch_size == 64
    assert cfg.ppo.clip_range == 0.2
    assert cfg.ppo.gae_lambda == 0.92
    assert (cfg.ppo.vf_coef, cfg.ppo.ent_coef) == (0.5, 0.01)
    assert (cfg.env.soc_ref, cfg.env.soc_penalty_weight) == (0.65, 1000.0)


def test_precedence_defaults_file_cli(tmp_path: Path) -> None:
    path = tmp_path / "c.toml"
    path.write_text("[ppo]\ngamma = 0.95\nn_steps = 256\n")
    cfg = load_config(path, ["ppo.n_steps=128"])
    assert cfg.ppo.gamma == 0.95  # file beats default
    assert cfg.ppo.n_steps == 128  # CLI beats file
    assert cfg.ppo.batch_size == 64  # default kept


def test_yaml_file(tmp_path: Path) -> None:
    path = tmp_path / "c.yaml"
    path.write_text("ppo:\n  net_arch: [32, 16]\nenv:\n  vehicle: prius-nhw20\n")
    cfg = load_config(path)
    assert cfg.ppo.net_arch == (32, 16)
    assert cfg.env.vehicle == "prius-nhw20"


def test_unknown_key_in_file_names_key_and_valid_ones(tmp_path: Path) -> None:
    path = tmp_path / "bad.toml"
    path.write_text("[ppo]\nlearning_rat = 0.1\n")
    with pytest.raises(ConfigError) as info:
        load_config(path)
    msg = str(info.value)
    assert str(path) in msg
    assert "'learning_rat'" in msg
    assert "learning_rate" in msg and "gamma" in msg


def test_unknown_section() -> None:
    with pytest.raises(
        ConfigError,
        match=r"unknown key 'ppoo'; valid keys are: agent, clone, data, env, guided, offline, offpolicy, "
        r"ppo, tracking",
    ):
        load_config(None, ["ppoo.gamma=0.1"])


def test_mistyped_value_names_field_and_value(tmp_path: Path) -> None:
    path = tmp_path / "bad.toml"
    path.write_text('[ppo]\nn_steps = "many"\n')
    with pytest.raises(ConfigError, match=r"ppo\.n_steps: expected an integer, got 'many'"):
        load_config(path)
    with pytest.raises(ConfigError, match=r"ppo\.gamma: expected a number, got 'x'"):
        load_config(None, ["ppo.gamma=x"])
    with pytest.raises(ConfigError, match=r"env\.action_map: 'x' is not one of 'linear', 'on-off', 'power'"):
        load_config(None, ["env.action_map=x"])


def test_bool_is_not_an_int(tmp_path: Path) -> None:
    path = tmp_path / "bad.toml"
    path.write_text("[ppo]\nn_steps = true\n")
    with pytest.raises(ConfigError, match="n_steps: expected an integer, got True"):
        load_config(path)


def test_cli_values_are_parsed_not_evaluated() -> None:
    with pytest.raises(ConfigError, match="expected a number"):
        load_config(None, ["ppo.gamma=__import__('os').getcwd()"])


def test_bad_override_syntax() -> None:
    with pytest.raises(ConfigError, match=r"expected section\.key=value"):
        load_config(None, ["ppo.gamma"])
    with pytest.raises(ConfigError, match=r"the key must be section\.key"):
        load_config(None, ["gamma=0.1"])


def test_replace_checks_keys_and_types() -> None:
    ppo = replace(PPOConfig(), gamma="0.99", net_arch=[8, 8])
    assert ppo.gamma == 0.99 and ppo.net_arch == (8, 8)
    with pytest.raises(ConfigError, match="unknown key 'gama'"):
        replace(PPOConfig(), gama=0.1)


def test_flatten_gives_dotted_keys() -> None:
    flat = flatten(load_config())
    assert flat["ppo.gamma"] == 0.9
    assert flat["ppo.net_arch"] == [64, 64]


def test_unknown_file_format(tmp_path: Path) -> None:
    path = tmp_path / "c.json"
    path.write_text("{}")
    with pytest.raises(ConfigError, match="unknown config format"):
        load_config(path)


ENV = {"MLFLOW_TRACKING_URI": "sqlite:////tmp/env.db", "MLFLOW_EXPERIMENT_NAME": "env-exp"}


def test_environment_beats_defaults_and_loses_to_file_and_set(tmp_path: Path) -> None:
    assert load_config(environ={}).tracking == TrackingConfig()
    env_only = load_config(environ=ENV)
    assert (env_only.tracking.mlflow_uri, env_only.tracking.experiment) == (
        "sqlite:////tmp/env.db",
        "env-exp",
    )
    path = tmp_path / "c.toml"
    path.write_text('[tracking]\nmlflow_uri = "sqlite:////tmp/file.db"\n')
    with_file = load_config(path, environ=ENV)
    assert with_file.tracking.mlflow_uri == "sqlite:////tmp/file.db"  # file beats environment
    assert with_file.tracking.experiment == "env-exp"  # the file does not set it
    with_set = load_config(path, ["tracking.mlflow_uri=sqlite:////tmp/set.db"], environ=ENV)
    assert with_set.tracking.mlflow_uri == "sqlite:////tmp/set.db"  # --set beats file


def test_an_empty_variable_counts_as_unset() -> None:
    cfg = load_config(environ={"MLFLOW_TRACKING_URI": "", "MLFLOW_EXPERIMENT_NAME": ""})
    assert cfg.tracking == TrackingConfig()


def test_os_environ_is_the_default_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("MLFLOW_EXPERIMENT_NAME", "from-shell")
    assert load_config().tracking.experiment == "from-shell"


def test_resolve_names_the_source_of_every_value(tmp_path: Path) -> None:
    path = tmp_path / "c.yaml"
    path.write_text("tracking:\n  experiment: file-exp\nppo:\n  net_arch: [8, 8]\n")
    resolved = resolve(path, ["ppo.gamma=0.5", "tracking.experiment=set-exp"], environ=ENV)
    assert set(resolved.sources) == set(flatten(resolved.config))
    assert resolved.sources["ppo.gamma"] == "--set"
    assert resolved.sources["tracking.experiment"] == "--set"  # --set over file over environment
    assert resolved.sources["ppo.net_arch"] == str(path)  # a list is one value
    assert resolved.sources["tracking.mlflow_uri"] == "env MLFLOW_TRACKING_URI"
    assert resolved.sources["ppo.learning_rate"] == "default"
    assert resolved.config.tracking.experiment == "set-exp" and resolved.config.ppo.net_arch == (8, 8)


def test_config_show_prints_sources_and_masks_credentials(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from workbench.cli import app

    path = tmp_path / "c.toml"
    path.write_text('[tracking]\nexperiment = "file-exp"\n')
    env = {"MLFLOW_TRACKING_URI": "postgresql://user:s3cret@127.0.0.1/x", "MLFLOW_EXPERIMENT_NAME": "env-exp"}
    args = ["config", "show", "--config", str(path), "--set", "ppo.gamma=0.5"]
    result = CliRunner().invoke(app, args, env=env)
    assert result.exit_code == 0, result.output
    lines = result.output.splitlines()
    assert "tracking.mlflow_uri = 'postgresql://user:***@127.0.0.1/x'  # env MLFLOW_TRACKING_URI" in lines
    assert f"tracking.experiment = 'file-exp'  # {path}" in lines
    assert "ppo.gamma = 0.5  # --set" in lines
    assert "ppo.n_steps = 512  # default" in lines
    result = CliRunner().invoke(app, [*args, "--json"], env=env)
    assert result.exit_code == 0, result.output
    payload = json.loads(result.output)
    assert payload["tracking"] == {
        "mlflow_uri": "postgresql://user:***@127.0.0.1/x",
        "experiment": "file-exp",
        "service_wait_s": 180.0,
    }
    assert payload["sources"]["tracking.mlflow_uri"] == "env MLFLOW_TRACKING_URI"
    assert payload["sources"]["tracking.experiment"] == str(path)
    assert "s3cret" not in result.output


def test_an_error_naming_a_credentialed_value_masks_it() -> None:
    from typer.testing import CliRunner

    from workbench.cli import app

    result = CliRunner().invoke(app, ["config", "show", "--set", "env.action_map=postgresql://u:s3cret@db/x"])
    assert result.exit_code == 2
    assert "env.action_map: 'postgresql://u:***@db/x' is not one of" in result.output
    assert "s3cret" not in result.output


def test_the_env_options_default_to_the_paper_and_travel_with_the_model_spec() -> None:
    """``action_map`` and ``soc_observation`` are recorded in model.json through ``to_dict(cfg.env)``,
    rebuilt by ``from_mapping`` (``run_config``), and the transfer's same-setup check names them; a spec
    saved before they existed reads as the paper's defaults."""
    from workbench.agents.training import _check_same_setup
    from workbench.config import EnvConfig, WorkbenchConfig, from_mapping, to_dict

    cfg = load_config()
    assert (cfg.env.action_map, cfg.env.soc_observation) == ("linear", "unit")
    chosen = load_config(overrides=["env.action_map=power", "env.soc_observation=band"])
    spec = {"ppo": to_dict(chosen.ppo), "env": json.loads(json.dumps(to_dict(chosen.env)))}
    assert from_mapping(EnvConfig, spec["env"], "model.json env") == chosen.env
    _check_same_setup(chosen, spec, "run-x")
    with pytest.raises(
        ValueError, match=r"env\.action_map: expert 'power', given 'linear'.*env\.soc_observation"
    ):
        _check_same_setup(WorkbenchConfig(), spec, "run-x")
    old = {
        "ppo": spec["ppo"],
        "env": {k: v for k, v in to_dict(EnvConfig()).items() if "soc_observation" not in k},
    }
    old["env"].pop("engine_on_min_power_kw")
    _check_same_setup(dataclasses.replace(chosen, env=EnvConfig()), old, "run-old")


# Keys of stored experts, students and studies: an option at its default must leave
# them as they are, or every stored expert, student and study would train again (OMITTED_AT_DEFAULT).
_STORED_KEYS = {
    None: ("1640a0edec6d4779", "1fd1c77ab21b45b9"),
    "studies/configs/ppo_tuned.toml": ("9c9c8fdd9cf08ca9", "20f97c24fe76f419"),
}
_STORED_STUDY_HASHES = {
    "ppo_paper": "5a94e1f1f896",
    "ppo_tuned": "0887d0372929",
    "ppo_tuned_power_map": "84262486c04d",
    "ppo_tuned_soc_band": "200fce31df4c",
}


@pytest.mark.parametrize("config_file", list(_STORED_KEYS))
def test_registry_keys_of_stored_configs_do_not_change(config_file: str | None) -> None:
    from workbench.paths import project_root
    from workbench.studies.experts import expert_key
    from workbench.studies.students import student_key

    path = None if config_file is None else project_root() / config_file
    cfg = load_config(path, [])
    data, uri = "44ae2b9776b6da2c", "sqlite:///mlflow.db"
    expert = expert_key(cfg, "n20-excl-s0", 0, 900000, None, data, uri)
    student = student_key(cfg, expert, "TDC1", "expert", 100, 0, data, uri)
    assert (expert, student) == _STORED_KEYS[config_file]


def test_study_config_hashes_of_stored_leaderboard_studies_do_not_change() -> None:
    from workbench.studies.board_spec import load_leaderboard, strategy_spec

    board = load_leaderboard()  # those studies trained with SB3's trainer, not the paper profile's own
    hashes = {s.key: strategy_spec(board, s, "paper", trainer="sb3").config_hash() for s in board.strategies}
    assert {k: hashes[k] for k in _STORED_STUDY_HASHES} == _STORED_STUDY_HASHES


def test_an_option_at_its_default_identifies_nothing_and_otherwise_does(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    import workbench.config as config
    import workbench.config.schema as schema

    monkeypatch.setattr(schema, "OMITTED_AT_DEFAULT", frozenset({"env.soc_observation"}))
    assert not config.identifies("env.soc_observation", "unit")
    assert config.identifies("env.soc_observation", "band")
    assert "soc_observation" not in config.result_dict(config.EnvConfig(), "env")
    assert config.result_dict(config.EnvConfig(soc_observation="band"), "env")["soc_observation"] == "band"
    assert not config.identifies("ppo.group_size", 3)  # RESULT_NEUTRAL at any value
    assert config.identifies("ppo.gamma", 0.9)


def test_dp_bc_with_an_off_policy_algorithm_is_refused() -> None:
    with pytest.raises(ConfigError, match=r"ppo\.pretrain = 'dp-bc' clones into a PPO policy before.*'sac'"):
        load_config(None, ["agent.algo=sac", "ppo.pretrain=dp-bc"])
    assert load_config(None, ["agent.algo=sac"]).ppo.pretrain == "none"


def test_env_preset_is_refused_naming_env_vehicle(tmp_path: Path) -> None:
    """A config of the preset era: a file, a YAML file or an override naming env.preset is told to use
    env.vehicle (not the generic unknown-key error), so the user knows what to rename."""
    toml = tmp_path / "old.toml"
    toml.write_text('[env]\npreset = "paper"\n')
    yml = tmp_path / "old.yaml"
    yml.write_text("env:\n  preset: prius-nhw20\n")
    for path, overrides, where in (
        (toml, [], str(toml)),
        (yml, [], str(yml)),
        (None, ["env.preset=paper"], "override 'env.preset=paper'"),
    ):
        with pytest.raises(ConfigError) as err:
            load_config(path, overrides)
        text = str(err.value)
        assert text.startswith(f"{where}: env.preset is env.vehicle"), text
        assert "--set env.vehicle=paper" in text and "unknown key" not in text
    assert load_config(None, ["env.vehicle=prius-nhw20"]).env.vehicle == "prius-nhw20"
