# @package _global_
# An Optuna search over the Mountain Car learner (Optuna's own API over Hydra's compose API,
# `pip install -e ".[distributed]"`):
#   python -m kernel_rl.run.search experiment=mountain_car_paper hparams_search=mountain_car_optuna search.n_trials=20
# Each trial is one run; the search maximises its final greedy evaluation's discounted return
# (eval.objective): with the paper's reward it is gamma^(steps to the top - 1), so fewer steps
# score higher (the plain return is 1 for any success). Its discount is fixed (eval.gamma), not
# the trial's algorithm.gamma, so that trials are scored alike. The study and the best trial so
# far are kept in search.dir (study.log, optimization_results.yaml): the same command resumes it.
eval:
  objective: discounted_return
  gamma: 0.99

search:
  direction: maximize
  study_name: mountain_car
  n_trials: 20
  seed: 0             # the TPE sampler's
  params:
    kernel.lengthscale: tag(log, interval(0.03, 0.3))
    algorithm.step.max_kl: tag(log, interval(0.05, 2.0))
    algorithm.gamma: interval(0.95, 0.995)
