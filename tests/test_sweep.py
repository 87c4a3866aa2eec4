"""``swarm sweep``: the grid, its files, input errors, diverged and crashing cells."""

from __future__ import annotations

import csv
import json
import textwrap
from pathlib import Path

import matplotlib.image
import pytest

from tools.cli import main
from tools.sweep import CSV_COLUMNS, parse_compare, parse_dts, parse_latencies, parse_losses

SHORT = ["--set", "sim.duration=1", "--set", "sim.rms_window=[0.5,1]"]
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def read_csv(path: Path) -> tuple[list[str], list[dict[str, str]]]:
    with path.open(newline="") as fh:
        reader = csv.DictReader(fh)
        return list(reader.fieldnames or []), list(reader)


def sweep(tmp_path: Path, *args: str) -> tuple[int, Path]:
    out = tmp_path / "out"
    code = main(["sweep", "paper_case1", *SHORT, *args, "--out", str(out), "--quiet"])
    return code, out


def test_tiny_sweep_writes_csv_json_png(tmp_path: Path) -> None:
    code, out = sweep(
        tmp_path,
        "--latency",
        "0,5ms",
        "--loss",
        "0,10%",
        "--seed",
        "3",
        "--compare",
        "compensation=none,default",
        "--jobs",
        "2",
    )
    assert code == 0
    header, rows = read_csv(out / "sweep.csv")
    assert header == list(CSV_COLUMNS)
    # compensation=default is the baseline itself: run once, under "default".
    assert len(rows) == 2 * 2 * 2
    cells = {(r["variant"], float(r["latency_ms"]), float(r["loss"])) for r in rows}
    assert cells == {
        (v, lat, loss)
        for v in ("default", "compensation=none")
        for lat in (0.0, 5.0)
        for loss in (0.0, 0.1)
    }
    for r in rows:
        assert r["diverged"] == "false" and r["error"] == ""
        assert float(r["worst_rms_tracking"]) > 0.0
        assert float(r["worst_rms_consensus"]) >= 0.0
        assert float(r["wall_s"]) > 0.0
        assert r["seed"] == "3" and int(r["steps"]) == 1000
    # The injected faults are visible per cell: 10 links at 1 kHz for 1 s.
    lossy = [r for r in rows if float(r["loss"]) == 0.1]
    assert all(0.07 < float(r["loss_measured"]) < 0.13 for r in lossy)
    delayed = [r for r in rows if float(r["latency_ms"]) == 5.0]
    assert all(float(r["mean_delay_ms"]) == pytest.approx(5.0) for r in delayed)
    # Delay changes the numbers: compensated and uncompensated cells differ at 5 ms.
    by_cell = {(r["variant"], r["latency_ms"], r["loss"]): r["worst_rms_tracking"] for r in rows}
    assert by_cell[("default", "5", "0")] != by_cell[("compensation=none", "5", "0")]

    data = json.loads((out / "sweep.json").read_text())
    assert data["latency_ms"] == [0.0, 5.0] and data["loss"] == [0.0, 0.1]
    assert [v["name"] for v in data["variants"]] == ["default", "compensation=none"]
    assert data["variants"][0]["aliases"] == ["compensation=default"]
    assert data["variants"][1]["overrides"] == ["controller.compensation=none"]
    assert len(data["cells"]) == 8
    assert "command" in data and data["seed"] == 3

    png = (out / "sweep.png").read_bytes()
    assert png.startswith(PNG_MAGIC)
    image = matplotlib.image.imread(out / "sweep.png")
    assert image.ndim == 3 and image.shape[0] > 100 and image.shape[1] > 200
    md = (out / "sweep.md").read_text()
    assert "**compensation=none**" in md and "| 10% |" in md


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--latency", "0,abc,5ms"], "'abc'"),
        (["--latency", "0,,5ms"], "item 2"),
        (["--loss", "0,150%"], "item 2 ('150%')"),
        (["--loss", "0,5,5%"], "twice"),
        (["--compare", "compensation"], "KEY=VALUE"),
        (["--compare", "compensation=bogus"], "compensation=bogus"),
        (["--jobs", "0"], "--jobs"),
        (["--jitter", "fast"], "--jitter"),
        (["--dt", "0,5ms"], "must be > 0"),
        (["--dt", "5,x"], "--dt: item 2"),
    ],
)
def test_bad_inputs_name_the_bad_item(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], args: list[str], needle: str
) -> None:
    code, out = sweep(tmp_path, "--latency", "0ms", "--loss", "0%", *args)
    assert code == 2
    err = capsys.readouterr().err
    assert "swarm: error:" in err and needle in err, err
    assert not (out / "sweep.csv").exists()


def test_parsers() -> None:
    assert parse_latencies("0,1,2,5,10,20ms") == [0.0, 1.0, 2.0, 5.0, 10.0, 20.0]
    assert parse_latencies("500us,1ms,2") == [0.5, 1.0, 2.0]
    assert parse_latencies("0.02s,0") == [0.0, 20.0]
    assert parse_losses("0,5,10,20%") == [0.0, 0.05, 0.1, 0.2]
    assert parse_losses("0.1,0") == [0.0, 0.1]
    variants = parse_compare(
        ["compensation=none,default", "controller.law=linear", "alpha=[40,30,15],[1,3,3]"]
    )
    assert [v.overrides for v in variants] == [
        ("controller.compensation=none",),
        ("controller.compensation=default",),
        ("controller.law=linear",),
        ("controller.alpha=[40,30,15]",),
        ("controller.alpha=[1,3,3]",),
    ]
    assert variants[2].name == "law=linear"
    assert parse_dts("0.5,1,2,5,10ms") == [0.5, 1.0, 2.0, 5.0, 10.0]
    assert parse_dts("20ms,500us") == [0.5, 20.0]


def test_dt_sweep_runs_each_control_period(tmp_path: Path) -> None:
    """``--dt`` is a third axis (sim.dt per cell); latency and loss default to 0 with it."""
    code, out = sweep(tmp_path, "--dt", "10,20ms", "--compare", "discretisation=implicit")
    assert code == 0
    _, rows = read_csv(out / "sweep.csv")
    assert {(r["variant"], float(r["dt_ms"])) for r in rows} == {
        (v, dt) for v in ("default", "discretisation=implicit") for dt in (10.0, 20.0)
    }
    for r in rows:
        assert float(r["latency_ms"]) == 0.0 and float(r["loss"]) == 0.0
        if r["diverged"] == "false":  # a diverged run stops early
            assert int(r["steps"]) == round(1.0 / (float(r["dt_ms"]) / 1e3))  # 1 s at dt
    data = json.loads((out / "sweep.json").read_text())
    assert data["dt_ms"] == [10.0, 20.0] and data["dt_swept"] is True
    assert (out / "sweep_dt.png").read_bytes().startswith(PNG_MAGIC)
    by_dt = (out / "sweep_dt.md").read_text()
    assert "| discretisation=implicit |" in by_dt and "20 ms" in by_dt
    assert "worst RMS tracking against dt" in (out / "sweep.md").read_text()


def test_diverging_variant_is_marked_not_crashed(tmp_path: Path) -> None:
    # Hurwitz gains with poles at -1000 rad/s: admissible, but the 1 ms loop blows up.
    code, out = sweep(
        tmp_path,
        "--latency",
        "0,1000ms",
        "--loss",
        "0%",
        "--compare",
        "alpha=[1e9,3e6,3000]",
        "--jobs",
        "1",
    )
    assert code == 0
    _, rows = read_csv(out / "sweep.csv")
    by = {(r["variant"], float(r["latency_ms"])): r for r in rows}
    for lat in (0.0, 1000.0):
        r = by[("alpha=[1e9,3e6,3000]", lat)]
        assert r["diverged"] == "true" and r["error"] == "" and r["worst_rms_tracking"] == ""
        assert int(r["steps"]) < 1000
    # A second of latency: every sample is past its timeout, the agents hold; no divergence.
    held = by[("default", 1000.0)]
    assert held["diverged"] == "false" and int(held["hold_steps"]) > 0
    assert "| 0% | diverged | diverged |" in (out / "sweep.md").read_text()
    assert (out / "sweep.png").read_bytes().startswith(PNG_MAGIC)


BOOM = textwrap.dedent(
    '''
    """A plant whose disturbance raises after 0.2 s, to crash one variant of a sweep."""
    from sitl.models import paper_agent


    class Boom:
        def __init__(self, index):
            self.inner = paper_agent(index)
            self.n = self.inner.n

        def f(self, x):
            return self.inner.f(x)

        def g(self, x):
            return self.inner.g(x)

        def d(self, x, t):
            if t > 0.2:
                raise RuntimeError("boom at t > 0.2")
            return self.inner.d(x, t)


    def boom(index=1):
        return Boom(index)
    '''
)


def test_crashing_cell_is_an_error_row_and_the_sweep_goes_on(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    (tmp_path / "boom_models.py").write_text(BOOM)
    monkeypatch.syspath_prepend(str(tmp_path))  # spawned workers inherit sys.path
    code, out = sweep(
        tmp_path,
        "--latency",
        "2ms",
        "--loss",
        "0%",
        "--compare",
        'agents.1.model="boom_models:boom"',
        "--jobs",
        "2",
    )
    assert code == 1
    _, rows = read_csv(out / "sweep.csv")
    assert len(rows) == 2
    for r in rows:
        if r["variant"] == "default":
            assert r["error"] == "" and r["diverged"] == "false"
        else:
            assert r["variant"] == 'agents.1.model="boom_models:boom"'
            assert "RuntimeError: boom at t > 0.2" in r["error"]
            assert r["diverged"] == "" and r["worst_rms_tracking"] == ""
    assert "boom at t > 0.2" in capsys.readouterr().err
    cells = json.loads((out / "sweep.json").read_text())["cells"]
    assert any("traceback" in c for c in cells)
    assert "error" in (out / "sweep.md").read_text()
    assert (out / "sweep.png").read_bytes().startswith(PNG_MAGIC)
