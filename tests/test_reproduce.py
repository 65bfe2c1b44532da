"""The reproduction pipeline: end to end (slow: 18 minutes on 2 cores of the 2026-12-16 host;
`pytest -m slow`), and the report's rendering of measured data."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_quick_reproduction_writes_its_report(tmp_path):
    cmd = [sys.executable, "-m", "benchmarks.reproduce", "--quick", "--out", str(tmp_path)]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=2400, cwd=ROOT)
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
    from benchmarks import reproduce

    sec = {"date": "d", "data": [
        {"seed": s, "env_steps": 48000, "gym_mean_return": r, "gym_success": 1.0}
        for s, r in ((0, -120.0), (1, -130.0))]}  # fmt: skip
    optimum = {"switches": 2, "best_mean_return": -97.5, "seeds": [
        {"seed": 0, "best_mean_return": -97.0}, {"seed": 1, "best_mean_return": -98.0}]}  # fmt: skip
    text = "\n".join(reproduce.gym_lines(sec, optimum))
    assert "| 0 | 48000 | -120.0 | 1.00 | -97.00 |" in text
    assert "within 2.5 steps per episode of the optimum, this learner is 27.5 steps short" in text
    # an optimum computed for other seeds' starts is not quoted as these starts' optimum
    optimum["seeds"] = optimum["seeds"][:1]
    text = "\n".join(reproduce.gym_lines(sec, optimum))
    assert "same starts is" not in text and "| 1 | 48000 | -130.0 | 1.00 | — |" in text
    assert "not computed (`reports/mountain_car_optimum.json` has seeds [0])" in text
    assert "benchmarks.mountain_car_optimum --seeds 0,1 --json" in text
    from benchmarks import mountain_car_optimum

    starts = [set(mountain_car_optimum.eval_starts(s)) for s in (100, 101)]
    assert len(starts[0]) == mountain_car_optimum.STARTS and not starts[0] & starts[1]
    row = {"overrides": ["a=1"], "first": -500.0, "best": -200.0, "last": -250.0,
           "largest_fall": 50.0}  # fmt: skip
    data = {"date": "d", "seeds": [0], "iterations": 4, "envs": {"pendulum": {"v": row}}}
    text = "\n".join(reproduce.control_lines(data))
    assert "| pendulum | v (`a=1`) | -500.0 | -200.0 | -250.0 | 50.0 |" in text


def test_rows_still_on_training_seeds_are_set_apart_from_the_held_out_figures():
    from benchmarks import reproduce

    def seeds(ids, it):
        return [{"seed": s, "near_optimal_iteration": it, "env_steps": 1000, "train_wall_s": 2.0,
                 "final_greedy_steps": 104, "last_near_optimal_share": 1.0,
                 "s_per_iteration": 1.0} for s in ids]  # fmt: skip

    rows = [{"name": "trained", "cap": 8, "overrides": [], "seeds": seeds(range(10), 6)},
            {"name": "held", "cap": 8, "overrides": [], "seeds": seeds(range(100, 110), 5)}]  # fmt: skip
    peer = [{"seed": s, "env_steps_to_near_optimal": None, "wall_s_to_near_optimal": None,
             "final_greedy_steps": None, "curve": [(1, None)]} for s in range(10)]  # fmt: skip
    text = "\n".join(reproduce.ablation_lines(rows, [("PPO", peer)], 102))
    results, rest = text.split("Not yet measured on the held-out seeds")
    assert "| held (cap 8) | 100-109 (held out) | 10/10 | 5.0 |" in results
    assert "trained" not in results.split("Overrides")[0] and "PPO" not in results
    assert "| trained (cap 8) | 0-9 (training) | 10/10 | 6.0 |" in rest
    assert "| PPO | 0-9 (training) | 0/10 |" in rest
    rows.pop(0)
    assert "Not yet measured" not in "\n".join(reproduce.ablation_lines(rows, [], 102))


def _benchmarks():
    from benchmarks import portfolio_report, reproduce

    return reproduce, portfolio_report


def test_a_seed_record_reports_the_first_near_optimal_the_final_and_the_last_3():
    """Trained to the cap: the first near-optimal iteration with the env steps and wall up to it,
    the greedy steps after the last iteration, and the near-optimal share of the last 3."""
    reproduce, _ = _benchmarks()
    steps = [200, 105, 110, 104, 150]  # optimum 100: near-optimal is <= 105
    history = [{"train/env_steps": 1000 * (i + 1), "time/collect_s": 1.0, "time/update_s": 2.0,
                "eval/steps_to_goal": s} for i, s in enumerate(steps)]  # fmt: skip
    r = reproduce.seed_record(
        {"near_optimal_iteration": 2, "eval_steps_to_goal": 150}, history, optimum=100
    )
    assert (r["near_optimal_iteration"], r["env_steps"], r["train_wall_s"]) == (2, 2000, 6.0)
    assert r["final_greedy_steps"] == 150
    assert r["last_near_optimal_share"] == 1 / 3  # 110, 104, 150
    never = reproduce.seed_record(
        {"near_optimal_iteration": None, "eval_steps_to_goal": None},
        [{**h, "eval/steps_to_goal": None} for h in history], optimum=100,
    )  # fmt: skip
    assert never["env_steps"] == 5000 and never["last_near_optimal_share"] == 0


def test_the_seeds_and_paths_interval_covers_a_bootstrap_over_both():
    """Seeds sharing one set of evaluation paths: the interval of seeds_and_paths is at least as
    wide as a two-level bootstrap (seeds, then the shared paths) of the same gains."""
    _, portfolio_report = _benchmarks()
    rng = np.random.default_rng(0)
    seeds, paths = 5, 400
    path_effect = rng.normal(0, 0.2, paths)  # shared by every seed
    gains = np.array([0.05 + rng.normal(0, 0.02) + path_effect + rng.normal(0, 0.1, paths)
                      for _ in range(seeds)])  # fmt: skip
    per_seed = []
    for g in gains:
        half = 1.96 * g.std(ddof=1) / np.sqrt(paths)
        per_seed.append({"mean": g.mean(), "ci_low": g.mean() - half, "ci_high": g.mean() + half})
    mean, half = portfolio_report.seeds_and_paths(per_seed)
    boot = []
    for _ in range(2000):
        s = rng.integers(0, seeds, seeds)
        p = rng.integers(0, paths, paths)
        boot.append(gains[s][:, p].mean())
    low, high = np.quantile(boot, [0.025, 0.975])
    assert mean == pytest.approx(gains.mean())
    assert half >= (high - low) / 2
    between = 2.78 * gains.mean(1).std(ddof=1) / np.sqrt(seeds)  # the t-interval alone
    assert half > between  # the path noise is counted


def test_the_reported_seeds_are_held_out():
    reproduce, portfolio_report = _benchmarks()
    assert not set(reproduce.REPORT_SEEDS) & set(reproduce.TRAINING_SEEDS)
    assert portfolio_report.REPORT_EVAL_SEED != 12345  # the default eval.seed settings met
    row = [{"seed": s} for s in reproduce.REPORT_SEEDS[:3]]
    assert reproduce.seed_range(row) == "100-102 (held out)"
    assert reproduce.seed_range([{"seed": 0}, {"seed": 9}]) == "0-9 (training)"


def test_a_resumed_section_keeps_each_seed_that_finished_with_the_same_config(tmp_path):
    """``train_seed(..., reuse=True)`` (``reproduce.py --resume``) keeps a finished run of the
    same config and trains again where the config differs or the run did not finish."""
    _benchmarks()
    from benchmarks import runs

    tiny = ["debug=tiny", "algorithm.iterations=1"]
    first = runs.train_seed(tmp_path, "x", 0, tiny, plots=False, experiment="")
    stamp = (first / "checkpoint.pt").stat().st_mtime_ns
    again = runs.train_seed(tmp_path, "x", 0, tiny, plots=False, experiment="", reuse=True)
    assert again == first and (again / "checkpoint.pt").stat().st_mtime_ns == stamp
    other = [*tiny, "algorithm.gamma=0.9"]
    cfg = runs.validate(runs.compose_config(["debug=tiny", "algorithm.iterations=1",
                                             "algorithm.gamma=0.9", "seed=0",
                                             "logger.progress=false", "plots=False",
                                             f"run_dir={first}"]))  # fmt: skip
    assert runs.not_kept(first, cfg) == "another config (algorithm.gamma)"
    runs.train_seed(tmp_path, "x", 0, other, plots=False, experiment="", reuse=True)
    assert (first / "checkpoint.pt").stat().st_mtime_ns != stamp  # another config: trained
    # an ablation seed's record is written beside the run: with it, the checkpoint is not needed
    reproduce, _ = _benchmarks()
    record = reproduce.recorded(first)
    (first / "checkpoint.pt").unlink()
    assert runs.not_kept(first, cfg, needs=("checkpoint.pt",)) == "no checkpoint.pt"
    kept = runs.train_seed(tmp_path, "x", 0, other, plots=False, experiment="", reuse=True,
                           needs=(reproduce.RECORD,))  # fmt: skip
    assert not (kept / "checkpoint.pt").exists() and reproduce.recorded(kept) == record
    runs.train_seed(tmp_path, "x", 0, other, plots=False, experiment="", reuse=True)
    assert (first / "checkpoint.pt").is_file()  # the default needs the checkpoint: trained
    summary = first / "summary.json"
    summary.write_text(summary.read_text().replace('"interrupted": false', '"interrupted": true'))
    assert runs.not_kept(first, cfg) == "interrupted"
    stamp = (first / "checkpoint.pt").stat().st_mtime_ns
    runs.train_seed(tmp_path, "x", 0, other, plots=False, experiment="", reuse=True)
    assert (first / "checkpoint.pt").stat().st_mtime_ns != stamp  # interrupted: trained again
    assert '"interrupted": false' in summary.read_text()


def test_the_ppo_section_keeps_each_finished_seed_of_the_same_config_and_budget(
    tmp_path, monkeypatch
):
    """``reproduce.py --sections ppo --resume``: a seed's row written as it finished is read
    back, not trained again; another budget trains it again."""
    reproduce, _ = _benchmarks()
    calls = []

    def fake(cfg, budget):
        calls.append((cfg.seed, budget))
        history = [{"env_steps": budget, "wall_s": 2.0, "steps_to_goal": 110.0}]
        return {"history": history, "near_optimal": None, "optimum": 102}

    monkeypatch.setattr(reproduce, "train_ppo", fake)
    first = reproduce.ppo(tmp_path, [100, 101], 4096, resume=True)
    assert calls == [(100, 4096), (101, 4096)]
    assert [r["final_greedy_steps"] for r in first] == [110.0, 110.0]
    assert reproduce.ppo(tmp_path, [100, 101], 4096, resume=True) == first
    assert len(calls) == 2  # both kept
    reproduce.ppo(tmp_path, [100], 8192, resume=True)
    assert calls[-1] == (100, 8192)  # another budget: trained again
    reproduce.ppo(tmp_path, [100], 8192)
    assert len(calls) == 4  # without resume: always trained


def test_ablation_rows_left_out_and_never_measured_stop_the_run_before_any_training(
    tmp_path, monkeypatch
):
    """``--rows 0`` into an out dir without the other rows' figures: refused naming row 1,
    before row 0 trains (it used to train the rows before the first missing one, then stop)."""
    reproduce, _ = _benchmarks()
    trained = []
    monkeypatch.setattr(reproduce, "train_seed", lambda *a, **k: trained.append(a))
    with pytest.raises(SystemExit, match="row 1 .* was never measured"):
        reproduce.ablation(tmp_path, [100], True, {0}, [], "2026-12-24")
    assert trained == []


def test_a_row_measured_again_is_judged_against_its_last_measurement_on_both_samples_noise(
    tmp_path, monkeypatch
):
    """Row 0 measured again on the same seeds: its near-optimal seeds against the kept ones with
    the interval of the change (2/10 against 5/10 is within the noise of two samples; 0/10
    against 10/10 is lost); the other rows, kept, are not judged; another seed set is not."""
    reproduce, _ = _benchmarks()
    names = list(reproduce.ABLATION)

    def row(name, hits, seeds=range(100, 110)):
        cap = reproduce.ABLATION.get(name, (0, 40))[1]
        return {"name": name, "cap": cap, "overrides": [], "date": "then", "seeds": [
            {"seed": s, "near_optimal_iteration": 5 if i < hits else None, "env_steps": 1,
             "train_wall_s": 1.0, "final_greedy_steps": None, "last_near_optimal_share": 0.0,
             "s_per_iteration": 1.0} for i, s in enumerate(seeds)]}  # fmt: skip

    def measure(hits, before):
        got = iter(row("", hits)["seeds"])
        monkeypatch.setattr(reproduce, "train_seed", lambda *a, **k: tmp_path)
        monkeypatch.setattr(reproduce, "recorded", lambda d: next(got))
        kept = [before, *(row(n, 10) for n in names[1:])]
        return reproduce.ablation(tmp_path, list(range(100, 110)), False, {0}, kept, "now")

    rows = measure(2, row(names[0], 5))
    assert rows[0]["before"]["near_optimal"] == 5 and "before" not in rows[1]
    d, low, high = rows[0]["before"]["change"]
    assert d == pytest.approx(-0.3) and low < -0.3 < 0 < high
    text = "\n".join(reproduce.ablation_lines(rows, [], 102))
    assert "measured again: 2/10 near-optimal seeds against 5/10 (then): change -0.30" in text
    assert "within the noise" in text
    assert reproduce.again_line(measure(0, row(names[0], 10))[0]).endswith(": lost")
    assert "before" not in measure(2, row(names[0], 5, seeds=range(10)))[0]
    # read back whole (--resume over finished seeds): the same measurement keeps its judgement
    again = {**row(names[0], 2), "before": rows[0]["before"]}
    assert measure(2, again)[0]["before"] == rows[0]["before"]
    assert "before" not in measure(2, row(names[0], 2))[0]
