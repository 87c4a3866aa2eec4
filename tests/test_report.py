"""tools.report and tools.figures: paper-style tables, figures, metrics recomputed from samples."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from sitl.scenario import load
from sitl.simulator import Trace
from tests.helpers import free_endpoint
from tools.cli import main
from tools.figures import plot_comparison, run_view
from tools.record import Recorder
from tools.report import (
    PAPER_TABLES,
    comparison_table,
    controller_law,
    load_run,
    max_relative_difference,
    paper_rows,
    run_table,
)

REPO = Path(__file__).resolve().parents[1]
WAIT = 30.0
SHORT = ["--set", "sim.duration=2", "--set", "sim.rms_window=[1,2]"]
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def short_sim(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("sim")
    assert main(["sim", "paper_case1", *SHORT, "--out", str(out), "--quiet"]) == 0
    return out


def copy_run(src: Path, dst: Path, *names: str) -> Path:
    dst.mkdir(parents=True, exist_ok=True)
    for name in names:
        shutil.copy(src / name, dst / name)
    return dst


def table_rows(markdown: str) -> list[list[str]]:
    """The cells of the first Markdown table in ``markdown``."""
    lines = [ln for ln in markdown.splitlines() if ln.startswith("|")]
    return [[c.strip() for c in ln.strip("|").split("|")] for ln in lines if "---" not in ln]


def parse_cell(text: str) -> float:
    """Inverse of the table's number format (``4.57×10⁻⁷``, ``0.0215``)."""
    mant, _, exp = text.partition("×10")
    digits = str.maketrans("⁻⁰¹²³⁴⁵⁶⁷⁸⁹", "-0123456789")
    return float(mant) * 10.0 ** int(exp.translate(digits)) if exp else float(mant)


def assert_png(path: Path) -> None:
    import matplotlib.image as mpimg

    data = path.read_bytes()
    assert data[:8] == PNG_MAGIC, path
    assert len(data) > 20_000, (path, len(data))  # a real plot, not an empty canvas
    img = mpimg.imread(path)
    assert img.shape[0] >= 300 and img.shape[1] >= 600
    assert img[..., :3].std() > 0.05  # not one flat colour


# -- swarm report on a short sim --------------------------------------------------------------


def test_report_writes_markdown_and_figures_for_a_short_sim(short_sim, tmp_path, capsys):
    run = copy_run(short_sim, tmp_path / "run", "metrics.json", "trace.npz")
    assert main(["report", str(run)]) == 0
    printed = capsys.readouterr().out
    assert "max relative difference: 0 (agree)" in printed
    md = (run / "report.md").read_text()
    names = {
        "trajectories",
        "tracking_errors",
        "consensus_errors",
        "disturbance_errors",
        "control_inputs",
        "overview",
    }
    for name in names:
        assert_png(run / f"{name}.png")
        assert f"({name}.png)" in md
        assert f"wrote {run / name}.png" in printed
    assert not (run / "state_errors.png").exists()  # full-state case: nothing is estimated

    rows = table_rows(md)
    assert rows[0] == ["Method", "E_ỹ1", "E_ỹ2", "E_ỹ3", "E_ỹ4", "E_e1", "E_e2", "E_e3", "E_e4"]
    labels = [r[0] for r in rows[1:]]
    assert labels[0].startswith("This run (barrier")
    assert labels[1] == "Paper Table 2: proposed method"
    assert labels[2] == "Paper Table 2: method [56] (state feedback-based)"
    assert labels[3].startswith("Ratio: this run / Paper Table 2: proposed method")
    assert all(len(r) == 9 for r in rows)
    assert rows[2][1:] == [
        "4.57×10⁻⁷",
        "8.87×10⁻⁷",
        "1.36×10⁻⁶",
        "1.33×10⁻⁶",
        "8.18×10⁻⁸",
        "5.72×10⁻⁷",
        "5.96×10⁻⁷",
        "5.27×10⁻⁷",
    ]
    assert rows[3][1:] == [
        "0.0215",
        "0.0288",
        "0.0401",
        "0.0413",
        "0.0143",
        "0.0123",
        "0.0103",
        "0.0138",
    ]
    metrics = json.loads((run / "metrics.json").read_text())
    ratio = [parse_cell(v) for v in rows[4][1:5]]
    expected = np.array(metrics["rms_tracking"]) / np.array(
        PAPER_TABLES["paper_case1"]["proposed"][0]
    )
    np.testing.assert_allclose(ratio, expected, rtol=5e-3)  # 3 significant digits
    assert "Not comparable with the paper" in md  # window [1, 2] is not the paper's (10, 15]


def test_case2_report_adds_state_estimation_figures(tmp_path):
    out = tmp_path / "c2"
    assert (
        main(
            [
                "sim",
                "paper_case2",
                "--set",
                "sim.duration=0.5",
                "--set",
                "sim.rms_window=[0.25,0.5]",
                "--out",
                str(out),
                "--quiet",
            ]
        )
        == 0
    )
    assert main(["report", str(out)]) == 0
    assert_png(out / "state_errors.png")
    md = (out / "report.md").read_text()
    assert "output feedback" in md and "ε = 0.005" in md
    assert [r[0] for r in table_rows(md)][2] == "Paper Table 3: proposed method"
    assert table_rows(md)[2][1:] == ["0.0014"] * 6 + ["5.74×10⁻⁷", "5.48×10⁻⁷"]


def test_recomputed_metrics_from_a_zenoh_recording_equal_the_runs(short_sim, tmp_path, capsys):
    """Replay the sim's samples as a lockstep swarm over Zenoh, record, report from run.mcap."""
    from bus.transport import Bus, make_config

    run = copy_run(short_sim, tmp_path / "rec", "metrics.json")
    ns = "reporttest"
    endpoint = free_endpoint()
    sc = load("paper_case1", SHORT[1::2])
    with Bus(make_config(listen=[endpoint]), ns=ns) as bus:
        rec = Recorder(bus, run / "run.mcap", ns, sc.n, sc.m)
        bus.declare_liveliness("recorder", 0)
        pub = subprocess.Popen(
            [
                sys.executable,
                str(REPO / "tests" / "test_record.py"),
                "publish",
                "--connect",
                endpoint,
                "--ns",
                ns,
                "--what",
                "trace",
                "--trace",
                str(short_sim / "trace.npz"),
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=dict(os.environ, PYTHONPATH=str(REPO)),
        )
        try:
            out, err = pub.communicate(timeout=WAIT * 2)
        finally:
            pub.kill()
        assert pub.returncode == 0, err
        sent = int(out.split()[-1])
        assert rec.wait_written(sent, WAIT), rec.counters()
        rec.close()
    (run / "record.json").write_text(
        json.dumps({"scenario": "paper_case1", "overrides": SHORT[1::2]})
    )
    rep = load_run(run)
    assert rep.source == "run.mcap"
    given = json.loads((run / "metrics.json").read_text())
    assert rep.max_rel_diff == 0.0
    for key in ("rms_tracking", "rms_consensus", "max_abs_u", "steps", "window_samples"):
        assert rep.recomputed[key] == given[key], key

    assert main(["report", str(run), "--check", "--no-figures"]) == 0
    printed = capsys.readouterr().out
    assert "recomputed from run.mcap" in printed and "(agree)" in printed

    # A bare recording (swarm record alone): report computes metrics.json from it.
    (run / "metrics.json").unlink()
    assert main(["report", str(run), "--no-figures"]) == 0
    computed = json.loads((run / "metrics.json").read_text())
    assert computed["rms_tracking"] == given["rms_tracking"]
    assert computed["rms_consensus"] == given["rms_consensus"]


def test_a_disagreeing_metrics_json_is_reported_and_fails_check(short_sim, tmp_path, capsys):
    run = copy_run(short_sim, tmp_path / "bad", "metrics.json", "trace.npz")
    metrics = json.loads((run / "metrics.json").read_text())
    metrics["rms_tracking"][2] *= 1.01
    (run / "metrics.json").write_text(json.dumps(metrics))
    assert main(["report", str(run), "--no-figures", "--check"]) == 1
    printed = capsys.readouterr().out
    assert "DISAGREE" in printed
    assert "DISAGREE" in (run / "report.md").read_text()
    rep = load_run(run)
    assert rep.max_rel_diff == pytest.approx(0.01 / 1.01, rel=1e-6)


def test_report_on_a_missing_or_empty_folder_fails_cleanly(tmp_path, capsys):
    assert main(["report", str(tmp_path / "nope")]) == 2
    assert main(["report", str(tmp_path)]) == 2
    assert "no metrics.json" in capsys.readouterr().err


# -- tables ------------------------------------------------------------------------------------


def test_which_paper_row_comes_first_follows_the_controller_law():
    assert controller_law({}) == "barrier"
    assert controller_law({"overrides": ['controller.law="linear"']}) == "linear"
    assert controller_law({"overrides": ["controller.law=linear"]}) == "linear"
    assert (
        controller_law({"controller_law": "barrier", "overrides": ["controller.law=linear"]})
        == "barrier"
    )
    assert paper_rows("paper_case1", "barrier")[0][0] == "Paper Table 2: proposed method"
    assert paper_rows("paper_case1", "linear")[0][0].startswith("Paper Table 2: method [56]")
    assert paper_rows("paper_case2", "linear")[0][1] == [0.0214, 0.0287, 0.0400, 0.0412]
    assert paper_rows("my_scenario") == []
    linear = {
        "scenario": "paper_case1",
        "controller_law": "linear",
        "mode": "inproc",
        "rms_tracking": [0.02, 0.03, 0.04, 0.04],
        "rms_consensus": [0.01] * 4,
    }
    rows = table_rows(run_table(linear))
    assert rows[2][0].startswith("Paper Table 2: method [56]")
    assert rows[4][0].startswith("Ratio: this run / Paper Table 2: method [56]")
    assert rows[4][1] == f"{0.02 / 0.0215:.3g}"


def test_comparison_table_puts_runs_beside_each_papers_rows():
    def metrics(name: str, ey: float, law: str = "barrier") -> dict:
        return {
            "scenario": name,
            "agents": [1, 2, 3, 4],
            "controller_law": law,
            "rms_tracking": [ey] * 4,
            "rms_consensus": [ey / 2] * 4,
        }

    md = comparison_table(
        [
            ("case 1", metrics("paper_case1", 1e-5)),
            ("case 2", metrics("paper_case2", 2e-3)),
            ("baseline", metrics("paper_case1", 0.03, "linear")),
        ]
    )
    rows = table_rows(md)
    assert len(rows[0]) == 9 and all(len(r) == 9 for r in rows)
    assert [r[0] for r in rows[1:4]] == ["case 1", "case 2", "baseline"]
    assert rows[1][1:] == ["1.00×10⁻⁵"] * 4 + ["5.00×10⁻⁶"] * 4
    assert rows[3][1] == "0.03"
    labels = [r[0] for r in rows[4:]]
    assert labels == [
        "Paper Table 2: proposed method",
        "Paper Table 2: method [56] (state feedback-based)",
        "Paper Table 3: proposed method",
        "Paper Table 3: method [56] (high-gain observer-based)",
    ]
    # Non-paper runs: no paper rows, as many columns as agents.
    other = table_rows(
        comparison_table(
            [
                (
                    "x",
                    {
                        "scenario": "mine",
                        "agents": [1, 2],
                        "rms_tracking": [1.0, None],
                        "rms_consensus": [0.5, 0.25],
                    },
                )
            ]
        )
    )
    assert other == [["Method", "E_ỹ1", "E_ỹ2", "E_e1", "E_e2"], ["x", "1", "–", "0.5", "0.25"]]


def test_max_relative_difference():
    a = {"rms_tracking": [1.0, 2.0], "steps": 10, "diverged": False, "worst_rms_tracking": None}
    assert max_relative_difference(a, dict(a)) == 0.0
    assert max_relative_difference(a, {**a, "rms_tracking": [1.0, 2.2]}) == pytest.approx(0.2 / 2.2)
    assert max_relative_difference(a, {**a, "rms_tracking": [1.0]}) == float("inf")
    assert max_relative_difference(a, {**a, "worst_rms_tracking": 1.0}) == float("inf")


# -- figures -------------------------------------------------------------------------------------


def test_comparison_figure_and_a_recording_without_disturbances(short_sim, tmp_path):
    sc = load("paper_case1", SHORT[1::2])
    trace = Trace.load(str(short_sim / "trace.npz"))
    view = run_view(trace, "proposed", sc.edges, sc.b)
    np.testing.assert_allclose(view.tracking[:, :, 0], trace.x[:, :, 0] - trace.y0[:, None, 0])
    # What a recording knows: no d, d_hat -> no disturbance figure, everything else drawn.
    recorded = Trace(
        ids=trace.ids,
        t=trace.t,
        x=trace.x,
        x_hat=trace.x_hat,
        y0=trace.y0,
        u=trace.u,
        d=np.full_like(trace.d, np.nan),
        d_hat=np.full_like(trace.d, np.nan),
        n=trace.n,
        m=trace.m,
        steps_done=trace.steps_done,
    )
    rec_view = run_view(recorded, "recorded", sc.edges, sc.b)
    assert rec_view.d_error is None and rec_view.x_error is not None
    assert np.isnan(rec_view.u[-1]).all()  # nothing is applied after the last sample
    path = plot_comparison([view, rec_view], tmp_path / "comparison.png", "proposed vs recorded")
    assert_png(path)
