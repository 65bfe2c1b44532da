"""The reproduction pipeline: end to end (slow: 18 minutes on 2 cores of the 2026-12-16 host;
`pytest -m slow`), and the report's rendering of measured data."""

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_quick_reproduction_writes_its_report(tmp_path):
    cmd = [
        sys.executable,
        str(ROOT / "benchmarks" / "reproduce.py"),
        "--quick",
        "--out",
        str(tmp_path),
    ]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=2400, cwd=tmp_path)
    assert out.returncode == 0, out.stderr[-3000:]
    report = (tmp_path / "README.md").read_text()
    for section in ("Mountain Car ablation (paper variant", "MountainCar-v0", "Portfolio"):
        assert section in report
    assert "Sharpe gain over B&H" in report and "The ceiling" in report
    figures = ("mountain_car.png", "portfolio_sharpe.png", "portfolio_log.png",
               "portfolio_policy.png", "portfolio_trajectories.png")  # fmt: skip
    for figure in figures:
        assert (tmp_path / figure).stat().st_size > 0


def test_the_report_quotes_the_gym_gap_and_the_control_curves():
    """The gym section's distance to the optimum and the control-curve rows, from their JSONs
    (the rendering only: no training)."""
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import reproduce

    sec = {"date": "d", "data": [
        {"seed": s, "env_steps": 48000, "gym_mean_return": r, "gym_success": 1.0}
        for s, r in ((0, -120.0), (1, -130.0))]}  # fmt: skip
    optimum = {"switches": 2, "best_mean_return": -97.5, "seeds": [
        {"seed": 0, "best_mean_return": -97.0}, {"seed": 1, "best_mean_return": -98.0}]}  # fmt: skip
    text = "\n".join(reproduce.gym_lines(sec, optimum))
    assert "| 0 | 48000 | -120.0 | 1.00 | -97.00 |" in text
    assert "within 2.5 steps per episode of the optimum, this learner is 27.5 steps short" in text
    row = {"overrides": ["a=1"], "first": -500.0, "best": -200.0, "last": -250.0,
           "largest_fall": 50.0}  # fmt: skip
    data = {"date": "d", "seeds": [0], "iterations": 4, "envs": {"pendulum": {"v": row}}}
    text = "\n".join(reproduce.control_lines(data))
    assert "| pendulum | v (`a=1`) | -500.0 | -200.0 | -250.0 | 50.0 |" in text
