"""``workbench data`` commands: ingest/list/show on small CSVs; select/check-pool/split/plot on real data."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from workbench.cli import app
from workbench.data.pool import default_manifest_path

runner = CliRunner()


def _has(output: str, text: str) -> bool:
    """``text`` appears in ``output`` ignoring whitespace (the shared error printer wraps long lines)."""
    return "".join(text.split()) in "".join(output.split())


needs_real = pytest.mark.realdata


def _trip_csv(path: Path, peak_kmh: float = 36.0) -> None:
    up = [peak_kmh * k / 10 for k in range(11)]
    speeds = up + [peak_kmh] * 20 + up[::-1]
    path.write_text("time_s,speed_kmh\n" + "".join(f"{k},{v!r}\n" for k, v in enumerate(speeds)))


@pytest.fixture()
def root(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    monkeypatch.setenv("WORKBENCH_ROOT", str(tmp_path))
    trips = tmp_path / "trips"
    trips.mkdir()
    _trip_csv(trips / "a.csv")
    _trip_csv(trips / "b.csv", peak_kmh=54.0)
    return tmp_path


def test_ingest_list_show(root: Path) -> None:
    result = runner.invoke(app, ["data", "ingest", str(root / "trips"), "--name", "fx", "--json"])
    assert result.exit_code == 0, result.output
    (summary,) = json.loads(result.output)
    assert (summary["name"], summary["n_cycles"], summary["n_rows"]) == ("fx", 2, 84)
    assert (root / "data" / "processed" / "fx" / "provenance.json").is_file()
    listed = json.loads(runner.invoke(app, ["data", "list", "--dataset", "fx", "--json"]).output)
    assert [r["cycle_id"] for r in listed] == ["a", "b"]
    assert listed[1]["max_speed_m_per_s"] == pytest.approx(15.0)
    shown = runner.invoke(app, ["data", "show", "b", "--dataset", "fx", "--json"])
    assert shown.exit_code == 0, shown.output
    payload = json.loads(shown.output)
    assert (payload["dataset"], payload["duration_s"], payload["speed_unit"]) == ("fx", 42, "km/h")
    assert payload["quality_events"] == {}
    table = runner.invoke(app, ["data", "show", "a", "--dataset", "fx"])
    assert table.exit_code == 0 and "max_speed_m_per_s" in table.output


def test_errors_exit_1_with_the_message(root: Path) -> None:
    runner.invoke(app, ["data", "ingest", str(root / "trips"), "--name", "fx"])
    unknown = runner.invoke(app, ["data", "show", "zz", "--dataset", "fx"])
    assert unknown.exit_code == 1
    assert _has(unknown.output, "unknown cycle id 'zz' in dataset 'fx'")
    (root / "trips" / "c.csv").write_text("time_s,speed_kmh\n0,1\n1,x\n")
    broken = runner.invoke(app, ["data", "ingest", str(root / "trips"), "--name", "fx2"])
    assert broken.exit_code == 1
    assert _has(broken.output, f"{root}/trips/c.csv, line 3, column 'speed_kmh': non-numeric value 'x'")
    skipped = runner.invoke(app, ["data", "ingest", str(root / "trips"), "--name", "fx2", "--skip-bad"])
    assert skipped.exit_code == 0, skipped.output
    assert "fx2: 2 cycles, 84 rows, 0 rejected, 0 repaired samples, 1 skipped files" in skipped.output
    report = json.loads(runner.invoke(app, ["data", "quality", "--dataset", "fx2", "--json"]).output)
    assert report["counts"] == [{"action": "skipped", "reason": "broken_file", "n": 1}]
    assert report["rejected_split_skipped"][0]["source_file"] == "c.csv"
    missing = runner.invoke(app, ["data", "list", "--dataset", "nope"])
    assert missing.exit_code == 1 and _has(missing.output, "run `make data`")


@needs_real
def test_select_reproduces_the_committed_manifest(tmp_path: Path) -> None:
    out = tmp_path / "pool.json"
    result = runner.invoke(app, ["data", "select", "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert out.read_text() == default_manifest_path().read_text()
    check = runner.invoke(app, ["data", "check-pool"])
    assert check.exit_code == 0, check.output


@needs_real
def test_check_pool_fails_on_an_edited_manifest(tmp_path: Path) -> None:
    manifest = json.loads(default_manifest_path().read_text())
    manifest["targets"]["TDC1"], manifest["targets"]["TDC2"] = (
        manifest["targets"]["TDC2"],
        manifest["targets"]["TDC1"],
    )
    edited = tmp_path / "pool.json"
    edited.write_text(json.dumps(manifest))
    result = runner.invoke(app, ["data", "check-pool", "--manifest", str(edited)])
    assert result.exit_code == 1
    assert _has(result.output, "'targets' differs from a fresh `workbench data select`")


@needs_real
def test_split_cli_matches_make_split() -> None:
    from workbench.data import load_pool, make_split

    result = runner.invoke(
        app, ["data", "split", "--n-source", "10", "--include-targets", "--seed", "3", "--json"]
    )
    assert result.exit_code == 0, result.output
    expected = make_split(load_pool(), 10, include_targets=True, seed=3)
    got = json.loads(result.output)
    assert got["split_id"] == expected.split_id
    assert tuple(got["source_ids"]) == expected.source_ids
    too_big = runner.invoke(app, ["data", "split", "--n-source", "21"])
    assert too_big.exit_code == 1 and _has(too_big.output, "the pool is too small")


@needs_real
def test_plot_writes_offline_html(tmp_path: Path) -> None:
    out = tmp_path / "pool.html"
    result = runner.invoke(app, ["data", "plot", "--out", str(out)])
    assert result.exit_code == 0, result.output
    html = out.read_text()
    assert "plotly.js v" in html or "Plotly" in html
    assert '<script src="https://cdn.plot.ly' not in html  # bundled, works offline
    assert "TDC1" in html and "TDC2" in html
    assert out.stat().st_size > 3_000_000
