"""write_report on synthetic bags whose errors are known by construction (conftest.py), written through
tmp_path: metric values, PASS/FAIL, recovery, tick gaps, figures, refusal of a bag missing a required
topic, the estimate-only report of a bag without ground truth, a bag from the rosbags Writer, the CLI."""
from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest

from quadmanip_bringup import cli
from quadmanip_bringup.bagfile import BagError
from quadmanip_bringup.report import PAPER_WRENCH_BOUNDS, write_report

AXES = ("x", "y", "z", "psi", "theta", "phi")
PNG = b"\x89PNG\r\n\x1a\n"


def _strict_json(path: Path) -> dict:
    def no_constant(name: str):
        raise AssertionError(f"{path} holds {name}, which is not JSON")
    return json.loads(path.read_text(), parse_constant=no_constant)


@pytest.fixture(scope="module")
def report(synthetic_bag: Path) -> tuple[dict, Path]:
    metrics = write_report(synthetic_bag)
    return metrics, synthetic_bag / "report"


@pytest.fixture(scope="module")
def report_no_truth(synthetic_bag_no_truth: Path, tmp_path_factory) -> tuple[dict, Path]:
    out = tmp_path_factory.mktemp("flight_report")
    return write_report(synthetic_bag_no_truth, out), out


def test_contact_wrench_error_is_the_constructed_one(report, synth):
    metrics, out = report
    s = synth.signals()
    after = s["t"] >= 3.0
    err = np.abs(s["f_hat"] - s["f_true"])[after]
    w = metrics["contact_wrench"]
    assert w["evaluated"] and w["samples"] == int(after.sum())
    for i, ax in enumerate(AXES):
        a = w["axes"][ax]
        assert a["max_abs_error"] == pytest.approx(err[:, i].max(), rel=1e-12)
        assert a["max_abs_error"] == pytest.approx(synth.WRENCH_AMPLITUDE[i], rel=1e-4)  # sin reaches ~1
        assert a["rms_error"] == pytest.approx(math.sqrt(np.mean(err[:, i] ** 2)), rel=1e-12)
        assert a["paper_bound"] == PAPER_WRENCH_BOUNDS[ax]
    assert _strict_json(out / "metrics.json")["contact_wrench"] == w


def test_pass_fail_against_the_paper_bounds(report):
    metrics, out = report
    w = metrics["contact_wrench"]
    assert {ax: a["pass"] for ax, a in w["axes"].items()} == {
        "x": True, "y": False, "z": True, "psi": True, "theta": False, "phi": True}
    assert w["all_pass"] is False and w["failed_axes"] == ["y", "theta"]
    assert metrics["verdict"]["contact_wrench_bounds"] == "FAIL"
    summary = (out / "summary.md").read_text()
    assert "**The paper's bound is NOT met** on: y, theta." in summary
    assert "| y | 0.03 N | 0.04 N |" in summary and "**FAIL**" in summary


def test_all_axes_within_bounds_pass(tmp_path, synth):
    half = np.array([PAPER_WRENCH_BOUNDS[ax] for ax in AXES]) * 0.5
    bag = synth.write_run(tmp_path / "good", ticks=3600, amplitude=half)
    metrics = write_report(bag, figures=False)
    assert metrics["figures"] == [] and not list((bag / "report").glob("*.png"))
    assert metrics["contact_wrench"]["all_pass"] is True
    assert metrics["verdict"]["contact_wrench_bounds"] == "PASS"
    assert "All six axes are within the paper's bounds." in (bag / "report" / "summary.md").read_text()


def test_tracking_before_after_step_and_recovery(report, synth):
    tr = report[0]["tracking"]
    assert tr["step_s"] == synth.STEP_S and "scenario.yaml" in tr["step_source"]
    assert tr["source"] == "ground truth chi_e"
    ripple_rms = 1e-3 / math.sqrt(2)
    for ax in AXES:
        a = tr["axes"][ax]
        assert a["before_step"]["rms"] == pytest.approx(ripple_rms, rel=0.02)
        assert a["before_step"]["max_abs"] == pytest.approx(1e-3, rel=1e-3)
    for ax in ("x", "y", "z", "psi"):
        rec = tr["axes"][ax]["recovery"]
        assert rec["recovery_s"] == 0.0 and rec["status"].startswith("no excursion")
        assert tr["axes"][ax]["after_step"]["rms"] == pytest.approx(ripple_rms, rel=0.02)
    theta = tr["axes"]["theta"]
    # 0.02 e^(-t/0.1) on top of the ripple: the 50 ms mean last tops the pre-step max once the bump
    # is down to ~1e-4 (0.1 ln(200) = 0.53 s); at least until it is under the band (0.1 ln(25) = 0.32 s)
    assert 0.3 < theta["recovery"]["recovery_s"] < 0.6
    assert theta["after_step"]["max_abs"] == pytest.approx(0.02, rel=0.05)
    phi = tr["axes"]["phi"]
    assert phi["recovery"]["recovery_s"] is None and phi["recovery"]["status"] == "not recovered"
    assert phi["after_step"]["rms"] == pytest.approx(0.01, rel=0.01)
    assert tr["all_recovered"] is False and tr["not_recovered_axes"] == ["phi"]
    assert "**Tracking does NOT recover after the step** on: phi." in (report[1] / "summary.md").read_text()


def test_counts_gaps_and_run_info(report, synth):
    m = report[0]
    ticks = m["topics"]["ticks"]
    meas = ticks[synth.T_MEAS]
    assert meas["missing"] == len(synth.MEAS_GAP) and meas["gaps"] == [[1000, 1004]]
    assert meas["first"] == 0 and meas["last"] == synth.N - 1 and meas["duplicates"] == 0
    assert ticks[synth.T_REF]["missing"] == 1 and ticks[synth.T_REF]["gaps"] == [[2000, 2000]]
    assert ticks[synth.T_ENV]["missing"] == 0 and ticks[synth.T_GT]["missing"] == 0
    assert ticks[synth.T_WTRUE]["tick_from_stamp"] and ticks[synth.T_WTRUE]["missing"] == 0
    assert m["topics"]["counts"][synth.T_MEAS] == synth.N - len(synth.MEAS_GAP)
    assert m["topics"]["counts"][synth.T_DIAG] == 5
    assert m["run"]["scenario"]["name"] == "synthetic" and m["run"]["run"]["engine"] == "synthetic"
    assert m["actuator_status_ticks"]["damped_jacobian_inverse"] == 10
    assert m["diagnostics"]["plant"]["worst"] == "WARN"
    env = m["environment"]
    assert env["stiffness_true_final"] == [0.1] * 6 and env["damping_true_final"] == [0.01] * 6
    assert env["forgetting_factor"]["min"] == pytest.approx(0.8 + 0.2 * math.exp(-(synth.N - 1) * synth.DT))


def test_figures_exist_and_are_not_trivial(report):
    metrics, out = report
    expected = {"contact_wrench_error.png", "contact_wrench.png", "ee_response.png", "tracking_error.png",
                "ee_path_3d.png", "forgetting_factor.png", "stiffness_damping.png"}
    assert set(metrics["figures"]) == expected
    for name in expected:
        data = (out / name).read_bytes()
        assert data[:8] == PNG and len(data) > 10_000, name


def test_bag_missing_a_required_topic_is_refused(tmp_path, synth, capsys):
    bag = synth.write_run(tmp_path / "noref", skip={synth.T_REF}, ticks=200)
    with pytest.raises(BagError, match="/quadmanip/reference"):
        write_report(bag)
    assert cli.main(["report", str(bag)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "/quadmanip/reference" in err and "Traceback" not in err
    assert not (bag / "report").exists()


def test_truncated_bag_gives_one_line(tmp_path, synth, capsys):
    bag = synth.write_run(tmp_path / "cut", ticks=200)
    mcap = next(bag.glob("*.mcap"))
    data = mcap.read_bytes()
    mcap.write_bytes(data[: len(data) // 2])
    assert cli.main(["report", str(bag)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "truncated" in err and "Traceback" not in err


def test_no_ground_truth_gives_an_estimate_only_report(report_no_truth, synth):
    metrics, out = report_no_truth
    assert metrics["mode"] == "estimate_only"
    w = metrics["contact_wrench"]
    assert w["evaluated"] is False and "no ground truth" in w["reason"]
    s = synth.signals()
    after = s["t"] >= 3.0
    for i, ax in enumerate(AXES):
        assert w["estimate"][ax]["max_abs"] == pytest.approx(np.abs(s["f_hat"][after, i]).max(), rel=1e-12)
    assert metrics["verdict"]["contact_wrench_bounds"] == "not evaluated"
    assert "forward kinematics" in metrics["tracking"]["source"]
    assert "contact_wrench_error.png" not in metrics["figures"]
    for name in ("contact_wrench.png", "ee_response.png", "ee_path_3d.png", "forgetting_factor.png"):
        assert (out / name).stat().st_size > 10_000
    summary = (out / "summary.md").read_text()
    assert "estimate-only" in summary and "Not evaluated: no ground truth" in summary
    assert metrics["environment"]["truth"].startswith("unknown")   # no params.yaml beside this bag


def test_bag_written_by_rosbags_is_accepted(tmp_path, synth):
    from rosbags.rosbag2 import StoragePlugin, Writer
    from quadmanip_bringup.definitions import message_definition
    bag = tmp_path / "foreign"
    ticks = 3300
    with Writer(bag, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        conns = {}
        for topic, type_name in synth.TYPES.items():
            d = message_definition(type_name)
            conns[topic] = writer.add_connection(topic, type_name, msgdef=d.text, rihs01=d.type_hash)
        for topic, log, raw in synth.messages(ticks=ticks):
            writer.write(conns[topic], log, raw)
    metrics = write_report(bag, figures=False)
    assert metrics["mode"] == "ground_truth"
    assert metrics["contact_wrench"]["samples"] == ticks - 3000
    assert metrics["topics"]["counts"][synth.T_MEAS] == ticks - len(synth.MEAS_GAP)


def test_cli_report_with_out(tmp_path, synthetic_bag, capsys):
    out = tmp_path / "elsewhere"
    assert cli.main(["report", str(synthetic_bag), "--out", str(out)]) == 0
    assert "contact-wrench bounds FAIL" in capsys.readouterr().out
    assert (out / "metrics.json").is_file() and (out / "summary.md").is_file()
    assert cli.main(["report", str(tmp_path / "nope")]) == 2
    assert "does not exist" in capsys.readouterr().err
    shutil.rmtree(out)


def test_plot_envelope_keeps_the_extremes():
    from quadmanip_bringup.report import envelope
    t = np.arange(30_001) * 1e-3
    y = np.sin(7 * t) + np.where(np.arange(t.size) == 12_345, 5.0, 0.0)
    y[100:200] = np.nan
    tt, yy = envelope(t, y, buckets=500)
    assert yy.size <= 2 * 500 + 60 and np.all(np.diff(tt) > 0)
    assert np.nanmax(yy) == np.nanmax(y) and np.nanmin(yy) == np.nanmin(y) and tt[-1] == t[-1]
