"""Masking credentials in URIs and free text before they are logged or printed."""

from __future__ import annotations

import pytest

from workbench.redact import mask_text, mask_uri, mask_values


@pytest.mark.parametrize(
    ("uri", "masked"),
    [
        ("http://user:password@host:5000", "http://user:***@host:5000"),
        ("https://user:p%40ss@mlflow.example.org/path", "https://user:***@mlflow.example.org/path"),
        ("postgresql://user:s3cret@127.0.0.1/x", "postgresql://user:***@127.0.0.1/x"),
        ("postgresql+psycopg2://user:s3cret@db:5432/optuna", "postgresql+psycopg2://user:***@db:5432/optuna"),
        # a raw "@" in the password: the userinfo ends at the last "@" of the netloc (urllib, requests)
        ("http://user:p@ss@host/x", "http://user:***@host/x"),
        # SQLAlchemy reads a database URI's password up to the first "@", "/" included
        ("postgresql://user:pa/ss@db/optuna", "postgresql://user:***@db/optuna"),
        (
            "postgresql://db/optuna?user=u&password=s3cret&sslmode=require",
            "postgresql://db/optuna?user=u&password=***&sslmode=require",
        ),
        ("http://host:5000/api?token=abc&x=1", "http://host:5000/api?token=***&x=1"),
    ],
)
def test_mask_uri_masks_the_password(uri: str, masked: str) -> None:
    assert mask_uri(uri) == masked
    assert mask_uri(masked) == masked  # idempotent


@pytest.mark.parametrize(
    "uri",
    [
        "http://user@host:5000",  # a user name without a password
        "postgresql://user@db/optuna",
        "http://127.0.0.1:5000",  # no userinfo
        "http://host:5000/path@with-at",  # an "@" in a web URI's path is not userinfo
        "sqlite:///mlflow.db",
        "sqlite:////tmp/a@b:c.db",  # an absolute SQLite path with "@" and ":" in it
        "http://user:@host",  # an empty password
        "studies/storage/studies.journal",  # a journal path, no URI
        "not a uri at all",
    ],
)
def test_mask_uri_leaves_uris_without_a_password_unchanged(uri: str) -> None:
    assert mask_uri(uri) == uri


def test_mask_text_masks_every_uri_and_password_pair_in_a_command_line() -> None:
    command = (
        "workbench study run source_count --storage postgresql://user:s3cret@db/optuna "
        "--set tracking.mlflow_uri=http://me:t0ken@mlflow:5000 --workers 2"
    )
    assert mask_text(command) == (
        "workbench study run source_count --storage postgresql://user:***@db/optuna "
        "--set tracking.mlflow_uri=http://me:***@mlflow:5000 --workers 2"
    )
    assert mask_text("host=db user=u password=s3cret dbname=x") == "host=db user=u password=*** dbname=x"
    assert mask_text("could not open 'postgresql://u:s3cret@db/x': refused") == (
        "could not open 'postgresql://u:***@db/x': refused"
    )
    plain = "sqlite:////tmp/mlflow.db has no run 0123abcd; max_tokens=5"
    assert mask_text(plain) == plain


def test_mask_values_masks_nested_strings_and_keeps_the_rest() -> None:
    record = {
        "config": {"tracking": {"mlflow_uri": "http://u:s3cret@h:5000", "experiment": "workbench"}},
        "net_arch": [64, 64],
        "pair": ("postgresql://u:s3cret@db/x", 1.5),
        "seed": 3,
        "none": None,
    }
    assert mask_values(record) == {
        "config": {"tracking": {"mlflow_uri": "http://u:***@h:5000", "experiment": "workbench"}},
        "net_arch": [64, 64],
        "pair": ("postgresql://u:***@db/x", 1.5),
        "seed": 3,
        "none": None,
    }
    assert record["config"]["tracking"]["mlflow_uri"] == "http://u:s3cret@h:5000"  # a copy, not in place
