"""The scripts in their reduced modes: outputs written, numbers sane (no timings)."""

from __future__ import annotations

import importlib.util
import re
import sys
from pathlib import Path
from types import ModuleType

import pytest

pytest.importorskip("matplotlib")
pytest.importorskip("tensorboard")

SCRIPTS = Path(__file__).resolve().parent.parent / "scripts"


def script(name: str) -> ModuleType:
    spec = importlib.util.spec_from_file_location(name, SCRIPTS / f"{name}.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


def table(text: str, first_column: str) -> dict[str, dict[str, str]]:
    """The markdown table of ``text`` whose header starts with ``first_column``: its rows by
    their first cell, each ``column -> cell``."""
    lines = text.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith(f"| {first_column} |"))
    header = [c.strip() for c in lines[start].strip("|").split("|")]
    rows = {}
    for line in lines[start + 2 :]:
        if not line.startswith("|"):
            break
        cells = [c.strip() for c in line.strip("|").split("|")]
        rows[cells[0]] = dict(zip(header, cells, strict=True))
    return rows


def percent(cell: str) -> float:
    return float(cell.rstrip(" %"))


def is_png(path: Path) -> bool:
    return path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and path.stat().st_size > 10_000


def test_reproduce_paper_quick_writes_tables_figure_and_runs(tmp_path: Path) -> None:
    out, runs = tmp_path / "results", tmp_path / "runs"
    script("reproduce_paper").main(["--quick", "--out", str(out), "--runs", str(runs)])
    table_2 = (out / "table_2.md").read_text()
    rows = re.findall(
        r"^\| (\d+) \| (fourier|lagrange|paper) \| ([\d.e+-]+) \|.*\| ([\d.]+) % \|",
        table_2,
        re.M,
    )
    assert [(m, s) for m, s, _, _ in rows] == [
        ("27", "fourier"), ("64", "fourier"),
        ("8", "lagrange"), ("27", "lagrange"), ("64", "lagrange"),
        ("8", "paper"), ("27", "paper"), ("64", "paper"),
    ]  # fmt: skip
    means = {(m, s): float(v) for m, s, v, _ in rows}
    # Degree-1 trigonometric least squares is exact from 3 nodes per joint; interpolation
    # improves with the movements.
    assert means[("27", "fourier")] < 1e-6 and means[("64", "fourier")] < 1e-6
    assert means[("64", "lagrange")] < means[("27", "lagrange")] < means[("8", "lagrange")]
    assert means[("64", "lagrange")] < 10  # the paper: 10 mm
    assert all(0 <= float(c) <= 100 for *_, c in rows)
    table_1 = (out / "table_1.md").read_text()
    assert "| 64 | lagrange |" in table_1 and "| 729 | fourier |" in table_1
    assert "## classic" in (out / "enlarged.md").read_text()
    assert is_png(out / "fig4.png")
    assert list(runs.glob("reproduce_paper/*/events.out.tfevents.*"))


def test_demo_quick_prints_the_table_and_writes_pngs_and_a_run(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out, runs = tmp_path / "results", tmp_path / "runs"
    script("demo").main(["--quick", "--out", str(out), "--runs", str(runs)])
    printed = capsys.readouterr().out
    line = next(row for row in printed.splitlines() if row.startswith("torch-psom, defaults"))
    mean, worst, degrees, converged = (float(v.rstrip("%")) for v in line.split()[-5:-1])
    # 125 movements on Chebyshev nodes, 0.1 mm sensors: the default fit's error (0.12 mm,
    # 0.29 max, 0.011 deg: least squares leaves about 1.2 sigma at 125 movements).
    assert 0.08 < mean < 0.18 and worst < 0.6 and degrees < 0.02 and converged == 100.0
    # The validation against the true frames is the model's own error, below the noisy one's.
    truth = re.search(r"only a simulation has: mean ([\d.]+) mm", printed)
    noisy = re.search(r"end frame: position \(mm\) mean ([\d.]+)", printed)
    assert truth is not None and noisy is not None
    assert 0.08 < float(truth[1]) < 0.18 < float(noisy[1])
    assert "the paper (Table II, noise-free)" in printed
    assert "validate on held-out movements:" in printed
    assert is_png(out / "demo_errors.png") and is_png(out / "demo_arm.png")
    assert list(runs.glob("demo/*/events.out.tfevents.*"))


def test_noise_study_quick_writes_its_table(tmp_path: Path) -> None:
    script("noise_study").main(["--quick", "--out", str(tmp_path)])
    row = (
        r"^\| 125 \| ([a-z0-9=, -]+) \| (uniform|chebyshev) \| ([\d.]+) / [\d.e-]+ "
        r"\| ([\d.e+-]+) \|"
    )
    rows = re.findall(row, (tmp_path / "noise.md").read_text(), re.M)
    assert len(rows) == 24
    error = {(fit, nodes, float(s)): float(e) for fit, nodes, s, e in rows}
    # 1 mm of noise at 125 movements: least squares leaves about 1.2 mm, the interpolating
    # PSOMs 2.7-3.2 mm (results/noise.md).
    at_1mm = {"fourier degree 1": (0.9, 1.5), "default fit": (0.9, 1.5),
              "lagrange, whole grid": (2.2, 4.0), "lagrange, local=4": (2.2, 4.0)}  # fmt: skip
    for fit, nodes, _ in error:
        low, high = at_1mm[fit]
        assert error[(fit, nodes, 0.0)] <= error[(fit, nodes, 1.0)]
        assert low < error[(fit, nodes, 1.0)] < high, (fit, nodes)
    # Least squares is linear in the noise: a tenth of the noise, a tenth of the error.
    fourier_1mm = error[("fourier degree 1", "chebyshev", 1.0)]
    assert error[("fourier degree 1", "chebyshev", 0.1)] == pytest.approx(
        fourier_1mm / 10, rel=0.05
    )
    # Least squares on the trigonometric basis averages the noise the others interpolate.
    fourier = error[("fourier degree 1", "chebyshev", 0.1)]
    assert fourier < 0.5 * error[("lagrange, whole grid", "chebyshev", 0.1)]
    assert error[("fourier degree 1", "chebyshev", 0.0)] < 1e-6


def test_big_batch_reports_identical_small_batch_answers(
    capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr("sys.argv", ["big_batch.py", "--count", "3000"])
    script("big_batch").main()
    printed = capsys.readouterr().out
    assert "3000 targets in" in printed
    assert "bit-identical to a solve of those alone: True" in printed


def test_flexible_quick_meets_issue_14_and_draws_the_figure(tmp_path: Path) -> None:
    out = tmp_path / "results"
    script("flexible").main(["--quick", "--out", str(out), "--logdir", str(tmp_path / "runs")])
    rows = table((out / "flexible.md").read_text(), "method")
    payloads = ["0 kg", "1.7 kg", "2 kg", "3.3 kg", "5 kg"]

    def means(name: str) -> list[float]:
        """The mean error (mm) at each judged payload: cells 'mean (max) [converged %]'."""
        return [float(rows[name][kg].split()[0]) for kg in payloads]

    ours = means("CompositeIK, payload as context")
    converged = [float(rows["CompositeIK, payload as context"][kg].split("[")[1].rstrip(" %]"))
                 for kg in payloads]  # fmt: skip
    # Issue 14: at most 0.06 mm at every payload, 99.9 % converged, and at 5 kg at most half
    # the better calibration's error.
    assert max(ours) <= 0.06 and min(converged) >= 99.9
    calibrated = [means(name)[-1] for name in rows if name.startswith("calibrated")]
    assert len(calibrated) == 2 and ours[-1] <= 0.5 * min(calibrated)
    # The payload's sag grows with the payload; the context follows it, one payload cannot.
    nominal = means("nominal model + PseudoInverseIK")
    assert nominal == sorted(nominal) and nominal[-1] > 0.4
    assert means("CompositeIK learned at 0 kg (no context)")[-1] > 5 * ours[-1]
    assert is_png(out / "flexible.png")
    assert list((tmp_path / "runs").glob("events.out.tfevents.*"))


def test_least_squares_quick_meets_every_row_of_issue_11(tmp_path: Path) -> None:
    script("least_squares").main(["--quick", "--out", str(tmp_path)])
    rows = table((tmp_path / "least_squares.md").read_text(), "data")
    assert len(rows) == 9
    # Issue 11's rows: (mean, max) position error (mm); every one converges on 99.9 %.
    limits = {
        "27 movements (paired grid, 3 per joint), fourier degree 1": (1e-3, 5e-3),
        "ClassicIK, 729 movements (3^6), fourier degree 1": (1e-3, 5e-3),
        "100 random movements (no grid), fourier degree 1": (1e-3, 5e-3),
        "default fit, 512 movements, 0.1 mm noise": (0.08, 0.35),
        "default fit, 512 movements, 0.01 mm noise": (0.008, 0.035),
        "default fit, the 512-grid measured twice, 0.1 mm noise": (0.05, 0.25),
        "default fit, 2048 random movements, 0.1 mm noise": (0.05, 0.25),
        "default fit, the 512-grid with 10 % of movements missing": (1e-3, 5e-3),
    }
    for name, (mean, worst) in limits.items():
        row = rows[name]
        assert float(row["pos mean"]) <= mean and float(row["pos max"]) <= worst, name
        assert percent(row["converged"]) >= 99.9, name
    # Least squares halves the noise: 0.5 sigma at 512 movements.
    assert 0.04 < float(rows["default fit, 512 movements, 0.1 mm noise"]["pos mean"]) < 0.07
    # +/-160 deg with the default starts: most targets exact, 99.5 % converged.
    wide = next(row for name, row in rows.items() if "+/-160 deg" in name)
    assert float(wide["pos median"]) <= 1e-3 and percent(wide["converged"]) >= 99.5


def test_cuts_quick_meets_issue_12(tmp_path: Path) -> None:
    script("cuts").main(["--quick", "--out", str(tmp_path)])
    text = (tmp_path / "cuts.md").read_text()
    arms = table(text, "arm | cuts")
    assert len(arms) == 5
    for name, row in arms.items():  # issue 12: exact, 99.9 % converged, every arm and cut
        assert float(row["pos mean"]) <= 1e-3 and float(row["pos max"]) <= 5e-3, name
        assert percent(row["converged"]) >= 99.9, name
    assert arms["KUKA LBR iiwa 14, URDF limits"]["starts"] == "128"  # its limits are wide
    paths = table(text, "arm | targets")
    assert len(paths) == 2
    for name, row in paths.items():  # warm starts follow the path without a branch jump
        assert float(row["max error (mm)"]) <= 5e-3, name
        step, true_step = (
            float(row["largest joint step (rad)"]),
            float(row["true path's largest step"]),
        )
        assert step <= 1.5 * true_step, name
    assert "| (1, 3, 5) | 4 | 3 | 9 | fourier |" in text


def test_end_frames_quick_meets_every_row_of_its_issue(tmp_path: Path) -> None:
    script("end_frames").main(["--quick", "--out", str(tmp_path)])
    text = (tmp_path / "end_frames.md").read_text()
    rows = {
        cells[0]: cells[1:]
        for cells in ([c.strip() for c in line.strip("|").split("|")] for line in text.splitlines())
        if len(cells) == 10 and cells[1].isdigit()
    }

    def errors(name: str) -> tuple[float, float, float, float, float]:
        """median, mean, max (mm), converged (%), fit (s) of a row."""
        cells = rows[name]
        median, mean, worst = (float(v) for v in cells[5].split(" / "))
        return median, mean, worst, float(cells[4].rstrip(" %")), float(cells[1])

    for name in ("PUMA 560, random", "perturbed PUMA 560 (seed 1), random",
                 "perturbed UR5 (seed 2), random"):  # fmt: skip
        median, mean, _, converged, _ = errors(name)
        assert median <= 1e-6 and mean <= 1e-5 and converged >= 99.9
    median, _, _, converged, _ = errors("KUKA LBR iiwa 14, URDF limits, random")
    assert median <= 1e-6 and converged >= 99.5
    noisy = next(n for n in rows if "sensors, random" in n)
    _, mean, worst, _, _ = errors(noisy)
    assert mean <= 0.06 and worst <= 0.25
    assert errors("perturbed PUMA 560, three surface tasks")[1] <= 1e-3
    one = rows["perturbed PUMA 560, one surface task"]
    assert one[5] == "refused" or "times worse" in one[-1]
    assert rows["perturbed PUMA 560, three surface tasks"][-1] == "(nothing)"
    # With noise the warning is what happens: far worse away from one task than from three.
    assert (
        errors(next(n for n in rows if "one surface task, 0.1" in n))[1]
        > 3 * errors(next(n for n in rows if "three surface tasks, 0.1" in n))[1]
    )
    # The end-frame fit needs the 13 movements its factors' unknowns need (6 joints), fewer
    # than the F_I fit (its speed beside the F_I fit's is the script's to print, not timed here).
    section = text.split("## The fewest")[1]
    fewest = dict(re.findall(r"^\| ([^|]+?) \| (\d+) \|", section, re.M))
    assert int(fewest["end-frame fit"]) <= 13 < int(fewest["fit with F_I"])
    assert int(fewest["end-frame fit from the nominal model (`nominal=`)"]) <= 10
    # A log in sessions: refused without the labels, exact with them in every session's frames.
    for line in text.split("## A log in sessions")[1].split("## ")[0].splitlines():
        cells = [c.strip() for c in line.strip("|").split("|")]
        if len(cells) == 5 and cells[1] in ("none", "given"):
            worst = max(float(e) for e in cells[3].split(" / "))
            assert cells[4].startswith("refused") if cells[1] == "none" else worst < 1e-6, cells
    # Past the rigid chain: kept and 3 times closer on the flexible arm, refused on the rigid one.
    residual = {
        (cells[0], cells[2]): cells
        for line in text.split("## Past the rigid chain")[1].splitlines()
        if len(cells := [c.strip() for c in line.strip("|").split("|")]) == 8 and cells[1].isdigit()
    }
    flexible = next(name for name, _ in residual if name.startswith("flexible"))
    noisy = next(name for name, _ in residual if "sensors" in name)
    mean = {key: float(cells[4].split(" / ")[0]) for key, cells in residual.items()}
    assert residual[flexible, "auto"][-1].endswith(": kept")
    assert mean[flexible, "off"] >= 3 * mean[flexible, "auto"]
    assert "refused" in residual[noisy, "auto"][-1]
    assert mean[noisy, "auto"] == mean[noisy, "off"]
