import numpy as np
import pytest

from bayesmpc.case_studies.wwtp.case_study import nominal_step
from bayesmpc.case_studies.wwtp.cli import main
from bayesmpc.case_studies.wwtp.data import DataSettings, load_dataset
from bayesmpc.case_studies.wwtp.plant import WWTPSettings


@pytest.fixture(scope="module")
def small_data(tmp_path_factory):
    out = tmp_path_factory.mktemp("data")
    assert (
        main(
            [
                "generate-data",
                "--out",
                str(out),
                "--runs",
                "2",
                "--days",
                "3",
                "--seed",
                "7",
                "--quiet",
            ]
        )
        == 0
    )
    return out


def test_dataset_columns_and_split(small_data):
    table, meta = load_dataset(small_data)
    for col in ("run", "k", "t", "X", "S", "F", "Sf", "d_X", "d_S", "split"):
        assert col in table.columns
    assert len(table) == 2 * 24 == meta["n_points"]
    assert meta["n_test"] == round(0.2 * len(table)) == int((table["split"] == "test").sum())
    assert meta["seed"] == 7 and meta["settings"]["data"]["runs"] == 2


def test_label_recomputes_from_row(small_data):
    table, _ = load_dataset(small_data)
    f = nominal_step(WWTPSettings())
    for _, row in table.sample(10, random_state=0).iterrows():
        pred = np.array(f([row.X, row.S], row.F, row.Sf)).ravel()
        assert row.X_next - pred[0] == pytest.approx(row.d_X, abs=1e-9)
        assert row.S_next - pred[1] == pytest.approx(row.d_S, abs=1e-9)


def test_dataset_is_deterministic(small_data, tmp_path):
    # the fixture simulates its two runs in parallel (one process per CPU), this one
    # in this process: the files must not depend on the number of workers
    assert (
        main(
            [
                "generate-data",
                "--out",
                str(tmp_path),
                "--runs",
                "2",
                "--days",
                "3",
                "--seed",
                "7",
                "--workers",
                "1",
                "--quiet",
            ]
        )
        == 0
    )
    for name in ("dataset.csv", "dataset.json"):
        assert (tmp_path / name).read_bytes() == (small_data / name).read_bytes()


def test_out_is_a_file(tmp_path, capsys):
    f = tmp_path / "file"
    f.write_text("x")
    with pytest.raises(SystemExit):
        main(["generate-data", "--out", str(f)])
    assert "not a directory" in capsys.readouterr().err


def test_bad_workers(tmp_path, capsys):
    from bayesmpc.case_studies.wwtp.data import generate_dataset

    with pytest.raises(ValueError, match="workers"):
        generate_dataset(WWTPSettings(), DataSettings(runs=1, days=1.0), seed=0, workers=0)
    with pytest.raises(SystemExit) as exc:
        main(["generate-data", "--out", str(tmp_path), "--workers", "0"])
    assert exc.value.code == 2
    assert "--workers" in capsys.readouterr().err


def test_bad_data_settings():
    with pytest.raises(ValueError, match="runs"):
        DataSettings(runs=0)
    with pytest.raises(ValueError, match="solver"):
        DataSettings(solver="nope")
    with pytest.raises(ValueError, match="test_fraction"):
        DataSettings(test_fraction=1.0)


def test_cli_help(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--help"])
    assert exc.value.code == 0
    assert "generate-data" in capsys.readouterr().out


def test_data_generation_uses_the_mpc_section(small_data, tmp_path):
    """A changed [mpc] weight reaches the data-generating nominal MPC (and dataset.json)."""
    config = tmp_path / "rate.toml"
    config.write_text("[mpc]\nRc = [50.0]\n")
    args = ["generate-data", "--out", str(tmp_path / "d"), "--runs", "2", "--days", "3"]
    assert main([*args, "--seed", "7", "--quiet", "--config", str(config)]) == 0
    table, meta = load_dataset(tmp_path / "d")
    base, base_meta = load_dataset(small_data)
    assert meta["settings"]["mpc"]["Rc"] == [50.0] and base_meta["settings"]["mpc"]["Rc"] == [5e3]
    # a 100x smaller rate weight lets the flow move faster: the inputs differ
    assert not np.allclose(table["F"].to_numpy(), base["F"].to_numpy())
