"""export(): CSV and Parquet round trips through tmp_path (read back with pyarrow and the csv module
equal the arrays the bag was written from), errors for an unknown topic or format, and the CLI."""
from __future__ import annotations

import csv
import math

import numpy as np
import pyarrow.parquet as pq
import pytest

from quadmanip_bringup import cli
from quadmanip_bringup.export import ExportError, export, file_name

TOPICS = ("/quadmanip/sim/ground_truth", "/quadmanip/sim/measurement", "/quadmanip/estimation/environment",
          "/quadmanip/sim/contact_wrench_true")


def _expected(synth) -> dict[str, dict[str, np.ndarray]]:
    s = synth.signals()
    k = np.arange(synth.N)
    meas = np.array([i for i in k if i not in synth.MEAS_GAP])
    q = np.zeros((synth.N, 8))
    q[:, 0:3] = s["ref"][:, 0:3] + [0.0, 0.0, 0.2]
    q[:, 3] = s["ref"][:, 3]
    cols = {
        "/quadmanip/sim/ground_truth": {"tick": k, "t": k * 1_000_000 / 1e9, "chi_e": s["chi"],
                                        "contact_wrench": s["f_true"], "chi_e_ref": np.full((synth.N, 6), np.nan),
                                        "dq": np.zeros((synth.N, 8))},
        "/quadmanip/sim/measurement": {"tick": meas, "t": meas * 1_000_000 / 1e9, "q": q[meas]},
        "/quadmanip/estimation/environment": {"tick": k, "contact_wrench": s["f_hat"],
                                              "forgetting_factor": s["eta"], "stiffness": s["stiffness"]},
        "/quadmanip/sim/contact_wrench_true": {"tick": k, "wrench.force.x": s["f_true"][:, 0],
                                               "wrench.torque.z": s["f_true"][:, 5]},
    }
    return cols


def _flat(name: str, arr: np.ndarray) -> dict[str, np.ndarray]:
    if arr.ndim == 1:
        return {name: arr}
    return {f"{name}_{i}": arr[:, i] for i in range(arr.shape[1])}


def test_parquet_round_trip(tmp_path, synthetic_bag, synth):
    paths = export(synthetic_bag, "parquet", TOPICS, tmp_path)
    assert [p.name for p in paths] == [file_name(t, "parquet") for t in TOPICS]
    assert paths[0].name == "quadmanip.sim.ground_truth.parquet"
    for topic, want in _expected(synth).items():
        table = pq.read_table(tmp_path / file_name(topic, "parquet"))
        assert table.schema.metadata[b"topic"] == topic.encode()
        for name, arr in want.items():
            for col, values in _flat(name, arr).items():
                got = table.column(col).to_numpy()
                np.testing.assert_array_equal(got, values, err_msg=f"{topic} {col}")
        if topic.endswith("ground_truth"):
            assert table.num_columns == 3 + 8 * 3 + 6 * 5 + 3   # tick t log_time_ns, q dq ddq, 5 x 6, wind_force
            assert "header.stamp" not in table.column_names and "chi_e_5" in table.column_names


def test_csv_round_trip(tmp_path, synthetic_bag, synth):
    export(synthetic_bag, "csv", TOPICS, tmp_path)
    for topic, want in _expected(synth).items():
        with open(tmp_path / file_name(topic, "csv"), newline="") as f:
            rows = list(csv.DictReader(f))
        for name, arr in want.items():
            for col, values in _flat(name, arr).items():
                got = np.array([float(r[col]) for r in rows])
                np.testing.assert_array_equal(got, values, err_msg=f"{topic} {col}")
        assert all(math.isnan(float(r["chi_e_ref_0"])) for r in rows[:3]) if topic.endswith("truth") else True


def test_unknown_topic_lists_the_available_ones(tmp_path, synthetic_bag):
    with pytest.raises(ExportError) as exc:
        export(synthetic_bag, "csv", ["/quadmanip/nope", "/quadmanip/sim/measurement"], tmp_path)
    msg = str(exc.value)
    assert "/quadmanip/nope" in msg and "available:" in msg and "/quadmanip/sim/ground_truth" in msg
    assert not list(tmp_path.iterdir())


def test_unknown_format(tmp_path, synthetic_bag):
    with pytest.raises(ExportError, match="unknown export format 'xlsx'.*csv, parquet"):
        export(synthetic_bag, "xlsx", ["/quadmanip/sim/measurement"], tmp_path)


def test_cli_export(tmp_path, synthetic_bag, capsys):
    assert cli.main(["export", str(synthetic_bag), "--format", "csv", "/quadmanip/reference",
                     "/diagnostics", "--out", str(tmp_path)]) == 0
    printed = capsys.readouterr().out.split()
    assert printed == [str(tmp_path / "quadmanip.reference.csv"), str(tmp_path / "diagnostics.csv")]
    with open(tmp_path / "diagnostics.csv", newline="") as f:
        assert next(csv.reader(f)) == ["tick", "t", "log_time_ns"]
    assert cli.main(["export", str(synthetic_bag), "--format", "csv", "/nope"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "/nope" in err and "available:" in err
