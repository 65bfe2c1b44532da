"""The reproduction pipeline end to end (slow: 18 minutes on 2 cores of the 2026-12-16 host;
`pytest -m slow`)."""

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
