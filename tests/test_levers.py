"""benchmarks/levers.py evaluates every env at about the same env-step budgets (its fixed
9-iteration schedule gave Pendulum-v1 28.8k steps where its docstring said 144k)."""

from benchmarks import levers


def test_each_env_is_evaluated_at_about_the_budgets():
    for env, per_iteration in (("pendulum", 64 * 200), ("cartpole", None), ("acrobot", None)):
        its, every = levers.schedule(env)
        assert its == every * len(levers.BUDGETS)
        if per_iteration is not None:
            assert every * per_iteration <= levers.BUDGETS[0] < (every + 1) * per_iteration
    assert levers.schedule("mountain_car") == (3, 1)  # 102,400 steps an iteration: every one
    # a setting that changes the steps of an iteration gets its own schedule (4 x 999 steps)
    assert levers.schedule("mountain_car_continuous", ["env.batch_size=4"]) == (36, 12)
