# A training run: one entry per swappable part. `python train.py group=option key=value ...`
defaults:
  - train_schema
  - _self_
  - kernel: rbf
  - policy: kernel
  - critic: kernel         # before the algorithm: a learner that reads no critic sets none
  - compression: random
  - exploration: none
  - algorithm: batch
  - env: mountain_car      # after the algorithm: an env group may choose its learner
  - collector: sync
  - logger: csv
  - experiment: null
  - hparams_search: null   # an Optuna search space, for python -m kernel_rl.run.search
  - debug: null            # a small run for trying things: debug=tiny (the tests' size)

seed: 0
device: cpu          # cpu | cuda | cuda:N
run_dir: null        # where outputs go (null: Hydra's run dir)
resume: null         # a run dir or a checkpoint file to continue from
resume_allow_changes: false  # resume with config changes beyond iterations/logger/eval/... (listed)
threads: null        # torch threads (null: all cores; under joblib, the cores shared among jobs)
checkpoint_every: 10
plots: true
eval:
  episodes: 10
  every: 5
  greedy: true
  stochastic: false   # also evaluate the stochastic policy (eval_stochastic/*)
  stop_near_optimal: false  # end the run at the first near-optimal evaluation (the task says what that is)
  seed: 12345
  objective: return   # what train.py returns (a sweeper's objective): return | discounted_return
  gamma: null         # the discount of eval/discounted_return (null: algorithm.gamma)

hydra:  # a directory per process: runs started in the same second never share one
  run:
    dir: outputs/${now:%Y-%m-%d}/${now:%H-%M-%S-%f}-${kernel_rl.pid:}
  sweep:
    dir: multirun/${now:%Y-%m-%d}/${now:%H-%M-%S-%f}-${kernel_rl.pid:}
    subdir: ${hydra.job.num}
  job:
    chdir: false
  callbacks:  # every job of a multirun is validated before the first one starts
    sweep_check:
      _target_: kernel_rl.run.cli.SweepCheck
