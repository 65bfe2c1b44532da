"""benchmarks/update_cost.py runs on the current API (it broke silently when the step rules
became classes): its scaling and roofline sections at a tiny size, and the figures they print."""

import torch

from benchmarks import update_cost


def test_each_learner_of_the_scaling_table_updates():
    for learner in ("vanilla", "natural", "samples", "vanilla+grid", "natural+grid"):
        seconds, values = update_cost.time_update(learner, 300)
        assert seconds > 0 and values.shape == (len(update_cost.PROBE), 1)
        assert torch.isfinite(values).all()


def test_the_roofline_splits_each_update_and_divides_it_by_the_gram_timed_after_it(tmp_path):
    r = update_cost.roofline(["debug=tiny"], iterations=3)
    assert r["N"] == 4 * 60 and r["B"] > 0 and r["gram_s"] > 0
    assert len(r["iterations"]) == 3
    assert r["gram_s"] == sorted(row["gram_s"] for row in r["iterations"])[1]  # the median
    assert 0 < r["train_wall_s"] and r["train_wall_grams"] == r["train_wall_s"] / r["gram_s"]
    assert r["train_wall_s"] >= sum(row["update_s"] for row in r["iterations"]) * 0.99
    assert r["critic_ratio_median"] == sorted(x["critic_ratio"] for x in r["iterations"])[1]
    for row in r["iterations"]:
        assert row["gram_s"] > 0 and row["ratio"] == row["update_s"] / row["gram_s"]
        assert row["critic_ratio"] == row["phases_s"]["critic"] / row["gram_s"]
        phases = row["phases_s"]
        assert phases["critic"] > 0 and phases["direction"] > 0 and phases["collect"] > 0
        inside = sum(phases[p] for p in ("critic", "gradient", "direction", "step", "compression"))
        assert inside <= row["update_s"] * 1.01
    assert 0 <= r["float32_gram_rel_error"] < 1e-5


def test_the_critic_fit_benchmark_times_both_solvers_and_checks_the_sketch():
    from benchmarks import critic_fit

    row = critic_fit.measure(3000, 2)
    for key in ("gram_s", "fresh_direct_s", "fresh_sketch_s", "shared_direct_s", "shared_sketch_s"):
        assert row[key] > 0
    assert row["sketch_within_tol"] and set(row["objective"]) == {"direct", "sketch"}
