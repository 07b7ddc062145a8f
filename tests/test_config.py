"""The configuration schema: precedence, strict keys, typed values."""

from __future__ import annotations

from pathlib import Path

import pytest

from workbench.config import ConfigError, PPOConfig, flatten, load_config, replace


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
    path.write_text("ppo:\n  net_arch: [32, 16]\nenv:\n  preset: prius-nhw20\n")
    cfg = load_config(path)
    assert cfg.ppo.net_arch == (32, 16)
    assert cfg.env.preset == "prius-nhw20"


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
    with pytest.raises(ConfigError, match=r"unknown key 'ppoo'; valid keys are: data, env, ppo, tracking"):
        load_config(None, ["ppoo.gamma=0.1"])


def test_mistyped_value_names_field_and_value(tmp_path: Path) -> None:
    path = tmp_path / "bad.toml"
    path.write_text('[ppo]\nn_steps = "many"\n')
    with pytest.raises(ConfigError, match=r"ppo\.n_steps: expected an integer, got 'many'"):
        load_config(path)
    with pytest.raises(ConfigError, match=r"ppo\.gamma: expected a number, got 'x'"):
        load_config(None, ["ppo.gamma=x"])
    with pytest.raises(ConfigError, match=r"env\.preset: 'prius' is not one of 'paper', 'prius-nhw20'"):
        load_config(None, ["env.preset=prius"])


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
