"""The benchmark suite's instruments: its statistics (against rliable on fixed arrays), its one
evaluation loop (on policies whose returns are known), the rl-zoo3 reader, SB3's batched view of
the project envs (against SB3's own copies), the PPO sweep's rows, and the report; end to end
with ``--quick`` (slow: needs ``pip install -e ".[bench]"``)."""

import json
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from benchmarks import stats, suite
from kernel_rl.run.cli import compose_config
from kernel_rl.run.validation import validate

ROOT = Path(__file__).resolve().parents[1]

FIXED = {
    "five": np.array([[3.0], [-1.0], [7.5], [2.0], [100.0]]),
    "uneven": np.array([[0.1, 5.0], [0.4, 4.0], [0.2, 9.0], [0.9, 1.0], [0.3, 2.0], [0.5, 0.0]]),
}


@pytest.mark.parametrize("name", sorted(FIXED))
def test_statistics_match_rliable(name):
    """Point estimates equal rliable's; the stratified bootstrap percentile intervals agree to
    within the resampling noise of 20,000 replications."""
    from rliable import library as rly
    from rliable import metrics

    x = FIXED[name]
    ours = {f.__name__: stats.interval(x, f, reps=20_000, seed=1) for f in (stats.iqm, stats.mean)}
    theirs = {
        "iqm": metrics.aggregate_iqm,
        "mean": lambda s: float(np.mean(s)),
    }
    for fname, func in theirs.items():
        point, ci = rly.get_interval_estimates(
            {"a": x}, lambda s, f=func: np.array([f(s)]), reps=20_000,
            random_state=np.random.RandomState(0),
        )  # fmt: skip
        assert ours[fname].estimate == pytest.approx(float(point["a"][0]), abs=1e-12)
        spread = float(x.max() - x.min())
        assert ours[fname].low == pytest.approx(float(ci["a"][0, 0]), abs=0.03 * spread)
        assert ours[fname].high == pytest.approx(float(ci["a"][1, 0]), abs=0.03 * spread)


def test_statistics_by_hand():
    assert stats.iqm([1.0, 2.0, 3.0, 4.0, 100.0]) == 3.0  # int(0.25 * 5) = 1 cut from each end
    assert stats.iqm([1.0, 2.0, 3.0]) == 2.0  # int(0.75) = 0: nothing cut
    assert tuple(stats.interval([4.0, 4.0, 4.0])) == (4.0, 4.0, 4.0)
    low, high = stats.Interval(1, 0, 2), stats.Interval(5, 3, 6)
    assert stats.verdict(high, low) == "ahead" and stats.verdict(low, high) == "behind"
    assert stats.verdict(low, stats.Interval(2, 1.5, 3)) == "tied"
    with pytest.raises(ValueError, match="finite"):
        stats.interval([1.0, float("nan")])
    with pytest.raises(ValueError, match="runs >= 1"):
        stats.interval([])


def test_proportion_intervals_match_newcombe_1998():
    """Wilson's interval and Newcombe's hybrid score interval of a difference (method 10)
    against the published examples (Newcombe 1998, Stat. Med. 17: 81/263; 56/70 - 48/80 and
    9/10 - 3/10, Table II)."""
    w = stats.wilson(81, 263)
    assert (w.low, w.high) == pytest.approx((0.2553, 0.3662), abs=5e-5)
    for (k1, n1, k2, n2), (low, high) in {(56, 70, 48, 80): (0.0524, 0.3339),
                                          (9, 10, 3, 10): (0.1705, 0.8090)}.items():  # fmt: skip
        d = stats.proportion_difference(k1, n1, k2, n2)
        assert d.estimate == pytest.approx(k1 / n1 - k2 / n2)
        assert (d.low, d.high) == pytest.approx((low, high), abs=5e-5)
    assert stats.wilson(0, 10).low == pytest.approx(0, abs=1e-15) and stats.wilson(10, 10).high == 1
    for bad in [(11, 10), (-1, 10), (0, 0), (1.5, 10)]:
        with pytest.raises(ValueError, match="successes"):
            stats.wilson(*bad)
    with pytest.raises(ValueError, match="confidence"):
        stats.wilson(1, 10, confidence=1.0)


@given(st.integers(1, 60), st.integers(1, 60), st.data())
def test_the_difference_interval_holds_its_estimate_and_flips_with_the_samples(n1, n2, data):
    k1, k2 = data.draw(st.integers(0, n1)), data.draw(st.integers(0, n2))
    d, swapped = (
        stats.proportion_difference(k1, n1, k2, n2),
        stats.proportion_difference(k2, n2, k1, n1),
    )
    assert -1 <= d.low <= d.estimate <= d.high <= 1
    assert (swapped.estimate, swapped.low, swapped.high) == pytest.approx(
        (-d.estimate, -d.high, -d.low)
    )
    wider = stats.proportion_difference(k1, n1, k2, n2, confidence=0.99)
    assert wider.low <= d.low + 1e-12 and wider.high >= d.high - 1e-12


def test_the_evaluation_loop_gives_known_returns():
    """MountainCar-v0 pushed left never gets up: -200 (the time limit) for every reset seed; the
    paper's Mountain Car from its fixed start under the bang-bang rule 'push with v >= 0' gets
    +1 (124 steps; 0.99^123 discounted at 0.99); CartPole's batched episodes equal the same episodes run one by one."""
    left = suite.evaluate(lambda o: np.zeros(len(o), dtype=np.int64), "MountainCar-v0")
    assert left == [-200.0] * suite.EPISODES
    paper = suite.tasks()["paper Mountain Car"]
    bang = suite.evaluate(
        lambda o: (o[:, 1] >= 0).astype(np.int64), paper.gym_id, paper.eval_kwargs, seeds=(1, 2)
    )
    assert bang == [1.0, 1.0]
    discounted = suite.evaluate(lambda o: (o[:, 1] >= 0).astype(np.int64), paper.gym_id,
                                paper.eval_kwargs, seeds=(1,), gamma=0.99)  # fmt: skip
    assert discounted == [pytest.approx(0.99**123)]  # the +1 comes at the 124th step

    def rule(o):
        return (o[:, 2] > 0).astype(np.int64)

    batched = suite.evaluate(rule, "CartPole-v1", seeds=(5, 6, 7))
    one_by_one = []
    for seed in (5, 6, 7):
        env = gym.make("CartPole-v1")
        obs, _ = env.reset(seed=seed)
        total, done = 0.0, False
        while not done:
            obs, r, term, trunc, _ = env.step(int(rule(obs[None])[0]))
            total, done = total + r, term or trunc
        one_by_one.append(total)
    assert batched == one_by_one and len(set(one_by_one)) > 1


def test_evaluation_seeds_are_disjoint_from_training_seeds():
    with pytest.raises(ValueError, match="also training seeds"):
        suite.check_seeds({suite.EVAL_SEEDS[3], 7})
    suite.check_seeds(set(range(100, 200)))


def test_zoo_hyperparams_reader():
    table = {
        "T-v0": {"n_envs": 4, "n_timesteps": 1e6, "policy": "MlpPolicy", "normalize": "dict(norm_obs=True, norm_reward=False)",
                 "gamma": 0.9, "learning_rate": "lin_0.001", "policy_kwargs": "dict(net_arch=[8], activation_fn=nn.ReLU)"},
        "W-v0": {"policy": "MlpPolicy", "env_wrapper": ["x"]},
    }  # fmt: skip
    hp = suite.zoo_hyperparams("ppo", "T-v0", table)
    assert hp["n_envs"] == 4 and hp["policy"] == "MlpPolicy" and "n_timesteps" not in hp
    assert hp["normalize"] == {"norm_obs": True, "norm_reward": False, "gamma": 0.9}
    assert hp["learning_rate"](1.0) == 0.001 and hp["learning_rate"](0.25) == 0.00025
    from torch import nn

    assert hp["policy_kwargs"] == {"net_arch": [8], "activation_fn": nn.ReLU}
    with pytest.raises(ValueError, match="env_wrapper"):
        suite.zoo_hyperparams("ppo", "W-v0", table)
    with pytest.raises(ValueError, match="no ppo entry"):
        suite.zoo_hyperparams("ppo", "X-v0", table)


def test_the_batched_vec_env_steps_like_sb3s_copies_of_the_gym_env():
    """``BatchedVecEnv`` (one batch of n copies) gives what SB3's ``make_vec_env`` over the
    gymnasium view gives, step for step: observations, rewards, dones, the terminal observation
    and the truncation flag, through terminations at the goal, out of the back and timeouts."""
    pytest.importorskip("stable_baselines3")
    from stable_baselines3.common.env_util import make_vec_env

    from benchmarks.batched_vec_env import BatchedVecEnv
    from kernel_rl.envs import MountainCarEnv

    kw = {"num_actions": 2, "start": "fixed", "back": "penalty", "reward": "paper",
          "max_steps": 150}  # fmt: skip
    ours = BatchedVecEnv(MountainCarEnv, 3, seed=0, **kw)
    sb3s = make_vec_env(lambda: gym.make("kernel_rl/MountainCar-v0", **kw), n_envs=3, seed=0)
    obs = ours.reset()
    assert np.array_equal(obs, sb3s.reset()) and obs.dtype == np.float32
    rng, ends = np.random.default_rng(0), {"goal": 0, "back": 0, "timeout": 0}
    for _ in range(500):
        # copies 0 and 1 pump energy, starting forward (to the top) or back (out of the back)
        action = np.array([obs[0, 1] >= 0, obs[1, 1] > 0, rng.integers(2)], dtype=np.int64)
        obs, reward, done, infos = ours.step(action)
        *theirs, their_infos = sb3s.step(action)
        for a, b in zip((obs, reward, done), theirs, strict=True):
            assert np.array_equal(a, b)
        for i, (a, b) in enumerate(zip(infos, their_infos, strict=True)):
            assert a["TimeLimit.truncated"] == b["TimeLimit.truncated"]
            assert np.array_equal(a.get("terminal_observation"), b.get("terminal_observation"))
            if done[i]:
                end = "timeout" if a["TimeLimit.truncated"] else "goal" if reward[i] > 0 else "back"
                ends[end] += 1
    assert min(ends.values()) > 0, ends
    with pytest.raises(ValueError, match="not all in"):
        ours.step(np.array([0, 2, 0]))
    with pytest.raises(ValueError, match="batch_size is set by"):
        BatchedVecEnv(MountainCarEnv, 2, **kw, batch_size=4)

    mixed = BatchedVecEnv(MountainCarEnv, 4, seed=0, **{**kw, "start": "mixed"}).reset()
    fixed = ours.reset()[0]
    assert np.array_equal(mixed[:2], [fixed, fixed]) and not np.isin(mixed[2:], fixed).all()


def _record(task, learner, seed, curve, budget):
    return {"task": task, "learner": learner, "seed": seed, "budget": budget, "curve": curve,
            "train_wall_s": 1.0, "env_steps": curve[-1][0], "config": "", "date": "d"}  # fmt: skip


def test_cells_read_each_budget_off_the_curve_and_give_verdicts(tmp_path):
    """A cell takes the last evaluation within its budget; a shorter run has no cell beyond its
    budget; kernel_rl's verdict is against the best peer; the report and PNG are written."""
    runs = {}
    for seed in range(5):
        kernel = [[0, [0.0]], [20_000, [100.0 + seed]], [50_000, [10.0]], [150_000, [10.0 + seed]]]
        ppo = [[0, [0.0]], [10_000, [40.0]], [20_000, [50.0 + seed]], [150_000, [200.0 + seed]]]
        sac = [[0, [0.0]], [20_000, [60.0 + seed]], [50_000, [70.0]]]
        for learner, curve, budget in (("kernel_rl", kernel, 150_000), ("ppo", ppo, 150_000),
                                       ("sac", sac, 50_000)):  # fmt: skip
            runs[f"{learner}{seed}"] = _record("Pendulum-v1", learner, seed, curve, budget)
    table = suite.cells(runs, ["Pendulum-v1"])["Pendulum-v1"]
    assert table[20_000]["kernel_rl"]["scores"] == [100.0, 101.0, 102.0, 103.0, 104.0]
    assert table[20_000]["kernel_rl"]["verdict"] == "ahead"  # vs SAC's 60-64
    assert table[50_000]["kernel_rl"]["verdict"] == "behind"  # 10 vs SAC's 70
    assert "sac" not in table[150_000] and table[150_000]["kernel_rl"]["verdict"] == "behind"
    # a peer measured on fewer than MIN_SEEDS seeds (runs in progress) judges nothing
    dqn = [[0, [0.0]], [20_000, [500.0]]]
    partial = {**runs, "dqn0": _record("Pendulum-v1", "dqn", 0, dqn, 50_000)}
    row = suite.cells(partial, ["Pendulum-v1"])["Pendulum-v1"][20_000]
    assert row["dqn"]["n"] == 1 and row["kernel_rl"]["verdict"] == "ahead"
    # nor is a kernel_rl cell of fewer seeds judged
    few = {k: r for k, r in runs.items() if not k.startswith("kernel_rl") or k == "kernel_rl0"}
    row = suite.cells(few, ["Pendulum-v1"])["Pendulum-v1"][20_000]
    assert row["kernel_rl"]["n"] == 1 and "verdict" not in row["kernel_rl"]
    invocation = {"date": "d", "host": "h", "command": "c", "wall_s": 60.0, "jobs": 2, "runs": 15}
    meta = {"seeds": list(range(5)), "invocations": [invocation]}
    suite.report(runs, meta, tmp_path)
    text = (tmp_path / "suite.md").read_text()
    assert "## 20,000 env steps" in text and "**ahead**" in text and "**behind**" in text
    assert "- d, `c` on h: 15 runs in 1.0 min, 2 at once" in text
    assert (tmp_path / "suite_Pendulum-v1.png").stat().st_size > 0
    assert "Levers" not in text  # no lever measured: no ablation section
    # a peer's run on a project env says whether its copies were one batch (else `mixed` lied)
    paper = {"task": "paper Mountain Car", "learner": "ppo", "config": "rl-zoo3 ppo/M"}
    assert suite.run_config(paper).endswith("(batch-1 copies: `start: mixed` always explored)")
    paper["config"] += f", {suite.BATCHED}"
    assert suite.run_config(paper) == paper["config"]
    assert suite.run_config({**runs["ppo0"], "config": "c"}) == "c"  # a gymnasium task
    (tmp_path / "levers").mkdir()
    (tmp_path / "levers" / "epochs.md").write_text(
        "# Lever `epochs`: on x\n\n| env |\n|---|\n| a |\n"
    )
    suite.report(runs, meta, tmp_path)
    text = (tmp_path / "suite.md").read_text()
    assert "## Levers: the ablation on training seeds" in text
    assert "### Lever `epochs`: on x\n\n| env |\n|---|\n| a |\n" in text
    # the off-policy learners' ablation: one store per variant, its overrides named
    variant = tmp_path / suite.ABLATION / "functional"
    variant.mkdir(parents=True)
    ablated = {k: {**r, "learner": "kernel_rl_sac", "overrides": ["algorithm.actor_update=x"]}
               for k, r in runs.items() if r["learner"] == "kernel_rl"}  # fmt: skip
    (variant / "suite.json").write_text(json.dumps({"runs": ablated}))
    suite.report(runs, meta, tmp_path)
    text = (tmp_path / "suite.md").read_text()
    assert "## The off-policy learners' ablation on training seeds" in text
    assert (
        "| functional | kernel_rl_sac | algorithm.actor_update=x | Pendulum-v1 | 20,000 | 102.0 "
        in text
    )


def test_the_actor_parts_table_takes_each_column_from_its_variants_later_first(tmp_path):
    """The kernel-only / linear-only / mixed table: each cell from its column's variant store at
    20k env steps, a later variant of the column replacing an earlier one's task; a task no
    store of a column has is a dash."""

    def store(variant, scores):  # {task: seed 0's score}, three seeds each
        runs = {f"{task}{s}": _record(task, "kernel_rl_sac", s, [[0, [0.0]], [20_000, [x + s]]],
                                      20_000) for task, x in scores.items() for s in range(3)}  # fmt: skip
        (tmp_path / variant).mkdir()
        (tmp_path / variant / "suite.json").write_text(json.dumps({"runs": runs}))

    store("adam", {"Pendulum-v1": -150.0})
    store("linear", {"Pendulum-v1": -140.0, "InvertedDoublePendulum-v5": 500.0})
    store("linear_parametric_lr", {"InvertedDoublePendulum-v5": 9000.0})
    lines = suite.actor_parts_table(tmp_path)
    rows = {line.split(" | ")[0][2:]: line.split(" | ")[1:] for line in lines if line.startswith("| ")
            and " [" in line}  # fmt: skip
    assert rows["Pendulum-v1"][0].startswith("-149.0 ")
    assert rows["Pendulum-v1"][0].endswith("`adam`")
    assert rows["Pendulum-v1"][1] == "—" and rows["Pendulum-v1"][2].endswith("`linear` |")
    assert rows["InvertedDoublePendulum-v5"][2].startswith("9001.0 ")
    assert rows["InvertedDoublePendulum-v5"][0] == "—"
    assert suite.actor_parts_table(tmp_path / "none") == []


@pytest.mark.slow
def test_quick_suite_runs_and_reports(tmp_path):
    pytest.importorskip("stable_baselines3")
    out = subprocess.run(
        [sys.executable, "-m", "benchmarks.suite", "--quick", "--out", str(tmp_path)],
        capture_output=True, text=True, timeout=1800, cwd=ROOT,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr[-3000:]
    data = json.loads((tmp_path / "suite.json").read_text())
    assert len(data["runs"]) == 10  # CartPole: kernel_rl, ppo; Pendulum: + sac; 2 seeds
    text = (tmp_path / "suite.md").read_text()
    assert "| CartPole-v1 |" in text and "| Pendulum-v1 |" in text
    assert (tmp_path / "suite_Pendulum-v1.png").stat().st_size > 0


def test_the_ppo_sweep_picks_the_best_mean_and_the_kernel_budget_is_read(tmp_path):
    from benchmarks import ppo_sweep

    def record(score):
        return {"curve": [[0, [0.0]], [100, [score, score]]]}

    names = list(ppo_sweep.SETTINGS)[:3]
    runs = {f"{names[0]}|0": record(0.3), f"{names[0]}|1": record(0.3),
            f"{names[1]}|0": record(0.9), f"{names[1]}|1": record(0.1),
            f"{names[2]}|0": record(0.4)}  # fmt: skip
    assert ppo_sweep.best_setting(runs, names, [0, 1]) is None  # names[2] lacks seed 1
    runs[f"{names[2]}|1"] = record(0.4)
    assert ppo_sweep.best_setting(runs, names, [0, 1]) == names[1]  # mean 0.5
    assert ppo_sweep.steps_of(ppo_sweep.GAMMA**102) == "103" and ppo_sweep.steps_of(0.0) == "—"
    rows = [{"name": "x: the defaults", "cap": 8, "seeds": [
        {"near_optimal_iteration": 5, "env_steps": 2048000},
        {"near_optimal_iteration": None, "env_steps": 3276800}]}]  # fmt: skip
    path = tmp_path / "reproduce.json"
    path.write_text(json.dumps({"sections": {"ablation": {"data": rows}}}))
    assert suite.kernel_budget(path) == 8 * 1024 * 400  # the cap's env steps, whatever the seeds
    rows[0]["cap"] = 4
    path.write_text(json.dumps({"sections": {"ablation": {"data": rows}}}))
    assert suite.kernel_budget(path) == 4 * 1024 * 400
    assert suite.kernel_budget() == 3276800  # the committed report's row


def test_the_ppo_sweeps_held_out_runs_become_a_row_of_the_reproduction_table():
    """Greedy steps come back from the discounted returns (the slowest episode's; None if one
    missed); the row counts the first evaluation within 1.05x the optimum, the final steps and
    the share of the last 3 evaluations near-optimal; nothing until the held-out runs are in."""
    from benchmarks import ppo_sweep, reproduce

    g = ppo_sweep.GAMMA
    assert ppo_sweep.greedy_steps([g**102, g**104]) == 105
    assert ppo_sweep.greedy_steps([g**102, 0.0]) is None
    assert ppo_sweep.greedy_steps([g**102, -1.0]) is None

    def record(seed, steps):  # one evaluation per entry of steps (None: the car stays down)
        curve = [[1000 * i, [0.0 if n is None else g ** (n - 1)] * 2] for i, n in enumerate(steps)]
        return {"seed": seed, "budget": 3000, "curve": curve, "train_wall_s": 1.0}

    names = list(ppo_sweep.SETTINGS)
    runs = {f"{n}|{s}": record(s, [None, 150 if i else 120])
            for i, n in enumerate(names) for s in ppo_sweep.TRAINING_SEEDS}  # fmt: skip
    assert ppo_sweep.held_out_rows(runs, 100) is None  # the best (names[0]) has no held-out run
    held = dict(zip(ppo_sweep.HELD_OUT_SEEDS, ([None, 120, 104, 103], [None, 130, 104, 140],
                                               [None, None, None, None], [103] * 4,
                                               [None, 104, 104, None]), strict=False))  # fmt: skip
    runs.update({f"{names[0]}|{s}": record(s, steps) for s, steps in held.items()})
    best, rows = ppo_sweep.held_out_rows(runs, 100)
    assert best == names[0] and [r["seed"] for r in rows] == list(ppo_sweep.HELD_OUT_SEEDS)
    assert [r["env_steps_to_near_optimal"] for r in rows] == [2000, 2000, None, 0, 1000]
    assert [r["final_greedy_steps"] for r in rows] == [103, 140, None, 103, None]
    line = reproduce.peer_line("PPO", rows, 100)
    # 4/5 near-optimal, median 1500 env steps, a final miss, last 3: (2 + 1 + 0 + 3 + 2) / 15
    assert line == "| PPO | 100-104 (held out) | 4/5 | — | — | 1500 | — | — | 53% | — |", line


def test_the_sweep_report_says_when_each_run_first_came_near_the_optimum(tmp_path):
    """Each cell: the final score, its steps, and the env steps of the first evaluation within
    1.05x the optimum (102 steps from the paper's start: 107.1), or never."""
    from benchmarks import ppo_sweep

    g = ppo_sweep.GAMMA
    curve = [[0, [0.0]], [250_000, [g**120]], [1_500_000, [g**106]], [3_000_000, [g**103]]]
    slow = [[0, [0.0]], [3_000_000, [g**109]]]  # 110 steps: above 107.1
    names = list(ppo_sweep.SETTINGS)[:2]
    runs = {f"{names[0]}|0": {"curve": curve}, f"{names[1]}|0": {"curve": slow}}
    assert ppo_sweep.near_optimal_at(runs[f"{names[0]}|0"], 102) == 1_500_000
    assert ppo_sweep.near_optimal_at(runs[f"{names[1]}|0"], 102) is None
    meta = {"invocations": [], "budget_is": "a test's"}
    ppo_sweep.report(runs, names, [0], [100], 3_000_000, meta, tmp_path)
    text = (tmp_path / "ppo_sweep.md").read_text()
    assert "(104 steps; near-optimal: 1.50M)" in text
    assert "(110 steps; near-optimal: never)" in text
    assert f"Best: {names[0]}" in text


def test_the_off_policy_learners_run_where_their_actions_allow():
    """kernel_rl_sac on every task (discrete actions through DiscreteSACLoss), kernel_rl_td3
    on the continuous ones and only on request."""
    known = suite.tasks()
    assert "kernel_rl_sac" in suite.learners_for("CartPole-v1", known["CartPole-v1"])
    assert "kernel_rl_td3" not in suite.learners_for("CartPole-v1", known["CartPole-v1"])
    assert {"kernel_rl_sac", "kernel_rl_td3", "sac"} <= set(
        suite.learners_for("Pendulum-v1", known["Pendulum-v1"])
    )
    assert set(suite.ON_REQUEST) <= set(suite.LEARNERS) and "kernel_rl_sac" not in suite.ON_REQUEST
    for name, task in known.items():  # the kernel Q-learner where actions are discrete
        assert ("kernel_rl_dqn" in suite.learners_for(name, task)) == (not task.continuous)


def test_kernel_rl_dqn_runs_rl_zoo3_s_dqn_schedule_with_its_own_choices_on_top():
    """The buffer, batch, start, exploration and cadence of rl-zoo3's DQN entry (Acrobot-v1:
    train_freq 4, gradient_steps -1, a target copy every 250 env steps; the paper's Mountain Car
    borrows MountainCar-v0's), SB3's env-step target interval as gradient steps; an ablation's
    overrides replace the choices, not the schedule; every row validates."""
    pytest.importorskip("rl_zoo3")
    acrobot = suite.kernel_overrides("kernel_rl_dqn", "Acrobot-v1")
    assert acrobot[: len(suite.OFF_POLICY["kernel_rl_dqn"])] == suite.OFF_POLICY["kernel_rl_dqn"]
    assert {"algorithm.train_freq=4", "algorithm.utd=1.0", "algorithm.batch_size=128",
            "algorithm.target_update_interval=250", "algorithm.exploration_final_eps=0.1",
            "algorithm.buffer_size=50000"} <= set(acrobot)  # fmt: skip
    assert acrobot[-len(suite.DQN_CHOICES) :] == suite.DQN_CHOICES
    cartpole = suite.kernel_overrides("kernel_rl_dqn", "CartPole-v1")  # 128 steps per 256
    assert {"algorithm.utd=0.5", "algorithm.target_update_interval=128"} <= set(cartpole)
    ablation = suite.kernel_overrides("kernel_rl_dqn", "Acrobot-v1", ["policy=kernel"])
    assert ablation == [*acrobot[: -len(suite.DQN_CHOICES)], "policy=kernel"]
    for name, task in suite.tasks().items():
        if not task.continuous:
            overrides = suite.kernel_overrides("kernel_rl_dqn", name)
            cfg = validate(compose_config([f"env={task.env_group}", *overrides]))
            assert cfg.algorithm.name == "dqn" and cfg.policy.head == "softmax"


def test_the_peers_run_where_their_actions_allow_with_a_zoo_entry_each():
    """DQN on the discrete tasks, SAC and CrossQ on the continuous ones; every peer's run reads
    rl-zoo3's hyperparameters (its own task's, or the borrowed one the task names)."""
    pytest.importorskip("rl_zoo3")
    for name, task in suite.tasks().items():
        peers = [p for p in suite.learners_for(name, task) if p in suite.PEERS]
        assert peers == (["ppo", "sac", "crossq"] if task.continuous else ["ppo", "dqn"])
        for peer in peers:
            hp = suite.zoo_hyperparams(peer, task.zoo.get(peer, task.gym_id))
            assert hp["policy"] == "MlpPolicy"
    assert suite.MAX_BUDGET["crossq"] == 20_000 and suite.MAX_BUDGET["dqn"] == 50_000


def test_a_run_s_commit_is_dirty_with_changed_code_not_with_changed_reports(tmp_path):
    def git(*cmd):
        subprocess.run(["git", "-C", str(tmp_path), *cmd], check=True, capture_output=True)

    git("init", "-q")
    (tmp_path / "reports").mkdir()
    for name in ("code.py", "reports/suite.json"):
        (tmp_path / name).write_text("0")
    git("add", ".")
    git("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "x")
    clean = suite.code_commit(tmp_path)
    assert len(clean) == 12 and "+" not in clean
    (tmp_path / "reports" / "suite.json").write_text("1")  # a suite writing its store
    assert suite.code_commit(tmp_path) == clean
    (tmp_path / "code.py").write_text("1")
    assert suite.code_commit(tmp_path) == clean + "+dirty"


def test_a_benchmarks_figures_carry_the_commit_and_the_command_that_measured_them(monkeypatch):
    monkeypatch.setattr("sys.argv", ["/repo/benchmarks/kernel_sum.py", "--accuracy", "1e-3"])
    got = suite.provenance()
    assert got == {"commit": suite.code_commit(),
                   "command": "python -m benchmarks.kernel_sum --accuracy 1e-3"}  # fmt: skip


def test_each_row_runs_its_own_learner_whatever_the_env_group_chooses():
    """kernel_rl is the on-policy batch learner even where an env group picks SAC; kernel_rl_sac
    adds a task's settings chosen on training seeds, except in an ablation (its overrides
    alone)."""
    assert suite.kernel_overrides("kernel_rl", "Pendulum-v1") == ["algorithm=batch"]
    sac = suite.kernel_overrides("kernel_rl_sac", "MountainCarContinuous-v0")
    assert sac == [*suite.OFF_POLICY["kernel_rl_sac"], *suite.SAC_TUNED["MountainCarContinuous-v0"]]
    ablation = suite.kernel_overrides("kernel_rl_sac", "MountainCarContinuous-v0", ["x=1"])
    assert ablation == [*suite.OFF_POLICY["kernel_rl_sac"], "x=1"]
    assert "exploration=density" not in suite.kernel_overrides(
        "kernel_rl_td3", "MountainCarContinuous-v0"
    )
    for learner, overrides in (("kernel_rl", ["algorithm=batch"]), ("kernel_rl_sac", sac)):
        cfg = validate(compose_config(["env=pendulum", *overrides]))
        assert cfg.algorithm.name == ("batch" if learner == "kernel_rl" else "sac")


def test_the_report_covers_every_stored_run_whatever_the_invocation_selects(tmp_path):
    """An invocation with --seeds and --tasks runs those alone, but its report is drawn from the
    whole store: every task, every seed."""
    runs = {}
    for name in ("Pendulum-v1", "CartPole-v1"):
        for seed in (100, 101):
            record = _record(name, "kernel_rl", seed, [[0, [0.0]], [20_000, [seed]]], 20_000)
            runs[suite.key(record)] = {**record, "host": "h", "commit": "c"}
    (tmp_path / "suite.json").write_text(json.dumps({"runs": runs, "invocations": []}))
    suite.main(["--report-only", "--seeds", "101", "--tasks", "Pendulum-v1",
                "--out", str(tmp_path)])  # fmt: skip
    text = (tmp_path / "suite.md").read_text()
    assert "| Pendulum-v1 | 100.5 " in text and "| CartPole-v1 | 100.5 " in text
    assert text.count("n=2") == 2 and "Training seeds 100, 101" in text


def test_suites_sharing_a_store_merge_and_stale_runs_rerun(tmp_path):
    """Two writers of one store (each holding an old copy) keep both runs; a run measured at
    another commit, or before runs recorded theirs, is stale only with --rerun-stale; a smaller
    budget always is."""
    store = tmp_path / "suite.json"
    with suite.locked(store) as data:
        data["runs"]["a"] = {"budget": 10, "commit": "abc"}
    with suite.locked(store) as first:  # a suite's view ...
        first["runs"]["b"] = {"budget": 10}
    with suite.locked(store) as second:  # ... and another's, read after it
        second["runs"]["c"] = {"budget": 10, "commit": "abc"}
    assert sorted(json.loads(store.read_text())["runs"]) == ["a", "b", "c"]
    runs = json.loads(store.read_text())["runs"]
    job = {"budget": 10}
    assert not suite.stale(runs["a"], job, "abc", rerun_stale=True)
    assert suite.stale(runs["a"], job, "def", rerun_stale=True)
    assert not suite.stale(runs["a"], job, "def", rerun_stale=False)
    assert suite.stale(runs["b"], job, "abc", rerun_stale=True)  # no commit recorded
    assert suite.stale(runs["a"], {"budget": 20}, "abc", rerun_stale=False)
    assert suite.stale(None, job, "abc", rerun_stale=False)
    commit = suite.code_commit()
    assert commit == "unknown" or len(commit.split("+")[0]) == 12


def test_the_benchmarks_import_as_a_user_runs_them(tmp_path):
    """As a user runs them (``python -m benchmarks.suite`` from the repo root, the installed
    package beside it): the suite's evaluation loop registers the project's ids, and
    reproduce.py imports (both imported a top-level ``envs`` that only the repo root provides)."""
    code = (
        "import numpy as np; from benchmarks import suite; "
        "r = suite.evaluate(lambda o: np.zeros(len(o), dtype=np.int64), "
        "'kernel_rl/MountainCar-v0', seeds=(7,)); print(r)"
    )
    done = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True,
                          text=True, timeout=300)  # fmt: skip
    assert done.returncode == 0, done.stderr[-2000:]
    done = subprocess.run([sys.executable, "-m", "benchmarks.reproduce", "--help"],
                          cwd=ROOT, capture_output=True, text=True, timeout=300)  # fmt: skip
    assert done.returncode == 0, done.stderr[-2000:]


def test_a_stopped_kernel_run_resumes_from_its_scratch_folder_to_the_same_curve(
    tmp_path, monkeypatch
):
    """A kernel_rl run stopped part way (here: by its own evaluation raising) resumes from the
    checkpoint in its scratch folder and ends with the curve of an unstopped run; a scratch
    folder left by another commit is started afresh."""
    probe = np.random.default_rng(0).uniform(-1, 1, size=(4, 3)).astype(np.float32)
    calls = {"n": 0, "stop_at": None}

    def fingerprint(act, env_id, kwargs=None):  # the actions on fixed states: the actor itself
        calls["n"] += 1
        if calls["n"] == calls["stop_at"]:
            raise KeyboardInterrupt
        return [float(a) for a in np.ravel(act(probe))]

    monkeypatch.setattr(suite, "evaluate", fingerprint)
    monkeypatch.setattr(suite, "RESUME_EVERY", 60)  # a checkpoint every 3 iterations of 20
    task = suite.tasks()["Pendulum-v1"]
    tiny = [*suite.OFF_POLICY["kernel_rl_sac"], "env.max_steps=20", "algorithm.hidden=[8]",
            "algorithm.batch_size=8", "algorithm.basis_size=8",
            "algorithm.learning_starts=10"]  # fmt: skip
    whole = suite.train_kernel_rl(task, 0, 200, tiny, tmp_path / "whole", "abc")
    assert [s for s, _ in whole["curve"]] == list(range(0, 201, 20))
    calls.update(n=0, stop_at=7)  # the start, then iterations 1-5 evaluated: stopped in 6
    with pytest.raises(KeyboardInterrupt):
        suite.train_kernel_rl(task, 0, 200, tiny, tmp_path / "cut", "abc")
    progress = json.loads((tmp_path / "cut" / suite.PROGRESS).read_text())
    assert len(progress["points"]) == 6
    calls.update(n=0, stop_at=None)
    resumed = suite.train_kernel_rl(task, 0, 200, tiny, tmp_path / "cut", "abc")
    assert resumed["curve"] == whole["curve"]
    assert calls["n"] == 10 - 3  # iterations 4-10: from the checkpoint after iteration 3
    assert 0 < resumed["train_wall_s"]
    calls.update(n=0)
    again = suite.train_kernel_rl(task, 0, 200, tiny, tmp_path / "cut", "another")
    assert again["curve"] == whole["curve"] and calls["n"] == 11  # afresh: the start and 10


def test_a_suite_worker_ends_when_the_suite_is_stopped():
    """A worker whose suite process is gone (re-parented) exits instead of running on orphaned
    into the scratch folder a restarted suite resumes: a parent starts a child watching it and
    exits at once; the child, which would sleep for a minute, is gone within seconds."""
    import os
    import time

    child = (
        "import time; from benchmarks.suite import exit_with_parent; "
        "exit_with_parent(PARENT, every=0.05); time.sleep(60)"
    )
    parent = (
        "import os, subprocess, sys; "
        f"code = {child!r}.replace('PARENT', str(os.getpid())); "
        "p = subprocess.Popen([sys.executable, '-c', code], stdout=subprocess.DEVNULL, "
        "stderr=subprocess.DEVNULL); print(p.pid, flush=True)"
    )
    root = Path(__file__).resolve().parents[1]
    out = subprocess.run([sys.executable, "-c", parent], capture_output=True, text=True,
                         cwd=root, timeout=60, check=True)  # fmt: skip
    pid = int(out.stdout.split()[0])

    def alive() -> bool:  # a zombie (exited, not yet reaped by its new parent) is gone
        try:
            return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
        except (FileNotFoundError, ProcessLookupError):
            return False

    deadline = time.monotonic() + 30
    while alive() and time.monotonic() < deadline:
        time.sleep(0.1)
    if alive():
        os.kill(pid, 9)
        raise AssertionError(f"the orphaned worker {pid} ran on after its parent ended")
