seed: 1
device: cpu
run_dir: /work/main/reports/runs/ablation/8/1
resume: null
resume_allow_changes: false
threads: null
checkpoint_every: 10
plots: false
env:
  name: mountain_car
  eval_name: null
  batch_size: 1024
  max_steps: 400
  options:
    num_actions: 2
    max_steps: ${env.max_steps}
    start: mixed
    back: penalty
    reward: paper
  eval_options:
    start: fixed
kernel:
  _target_: kernel_rl.kernels.RBFKernel
  lengthscale: 0.1
policy:
  head: auto
  capacity: 2000
  normalize: bounds
  init_log_std: 0.0
  mean_bound: 3.0
  parametric_hidden: []
  parametric_lr: 0.001
  backend: dense
  atol: 0.0001
  tol: 0.0
algorithm:
  name: batch
  iterations: 8
  gamma: 0.98
  returns: reward_to_go
  baseline: critic
  episodes: all
  normalize_advantage: false
  entropy_coef: 0.0
  direction: natural
  basis: auto
  basis_size: 625
  fisher_regularization: 0.001
  fisher_samples: null
  step: kl
  max_kl: 0.5
  kl_growth: 2.0
  kl_span: 16.0
  reject_worse: false
  eta: 1.0
  delta: 5.0
  decay_steps: 10.0
  decay_power: 1.0
  regularization: 0.0
  reuse_batches: 0
  importance: self_normalized
  importance_clip: 10.0
  beta: 0.95
  update_every: 50
critic:
  name: kernel
  advantage: gae
  gae_lambda: 0.95
  hidden:
  - 64
  - 64
  lr: 0.001
  updates: 5
  ridge: 0.0001
  budget: 625
  lengthscale: null
  sweeps: 3
  stored_batches: 0
  shared_basis: false
  max_samples: null
compression:
  name: random
  budget: 1500
  tol: 0.0
  eps: 1.0e-08
collector:
  name: sync
  num_workers: 2
  ray_address: null
  ray_num_cpus: null
  cpus_per_worker: 1
logger:
  name: csv
  progress: false
  tracking_uri: null
  experiment: kernel_rl
eval:
  episodes: 10
  every: 1
  greedy: true
  stochastic: false
  seed: 12345
  stop_near_optimal: true
