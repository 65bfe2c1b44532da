# @package _global_
# Optuna search over the Mountain Car learner (hydra-optuna-sweeper, `pip install -e ".[distributed]"`):
#   python train.py -m experiment=mountain_car_paper hparams_search=mountain_car_optuna hydra.sweeper.n_trials=20
# Each trial is one run; train.py returns its final greedy evaluation's discounted return
# (eval.objective), which the sweep maximises: with the paper's reward it is gamma^(steps to the
# top - 1), so fewer steps score higher (the plain return is 1 for any success). Its discount is
# fixed (eval.gamma), not the trial's algorithm.gamma, so that trials are scored alike.
# Hydra writes the best parameters and value to <sweep dir>/optimization_results.yaml.
defaults:
  - override /hydra/sweeper: optuna
  - override /hydra/sweeper/sampler: tpe

eval:
  objective: discounted_return
  gamma: 0.99

hydra:
  sweeper:
    direction: maximize
    study_name: mountain_car
    n_trials: 20
    n_jobs: 1          # trials asked per batch (the launcher runs a batch's jobs)
    sampler:
      seed: 0
    params:
      kernel.lengthscale: tag(log, interval(0.03, 0.3))
      algorithm.step.max_kl: tag(log, interval(0.05, 2.0))
      algorithm.gamma: interval(0.95, 0.995)
