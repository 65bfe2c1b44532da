seed: 102
device: cpu
run_dir: /tmp/meas/repro50/runs/ablation/5/102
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
    shaping: 0.0
    shaping_gamma: ${algorithm.gamma}
    start: mixed
    back: penalty
    reward: paper
  eval_options:
    start: fixed
kernel:
  _target_: kernel_rl.rkhs.kernels.RBFKernel
  lengthscale: 0.1
policy:
  head: auto
  capacity: 2000
  normalize: bounds
  init_log_std: 0.0
  state_log_std: false
  mean_bound: 3.0
  parametric_hidden: null
  parametric_lr: 0.001
  backend: dense
  atol: 0.0001
  tol: 0.0
  rtol: 0.0
  noise: white
  noise_features: 256
  noise_lengthscale: null
  noise_correlation: 1.0
algorithm:
  name: batch
  iterations: 8
  gamma: 0.98
  direction:
    _target_: kernel_rl.optim.NaturalDirection
    fisher_regularization: 0.001
    fisher_samples: null
  step:
    _target_: kernel_rl.optim.KLStep
    max_kl: 0.5
    at_basis: false
  basis: auto
  basis_size: 625
  regularization: 0.0
  returns: reward_to_go
  baseline: critic
  episodes: all
  normalize_advantage: false
  entropy_coef: 0.0
  reject_worse: false
  reuse_batches: 1
  importance: self_normalized
  importance_clip: 10.0
  epochs: 1
  max_total_kl: 1.0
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
  basis: fresh
  max_samples: null
  solver: sketch
  sketch_rows: 20000
  tol: 0.01
compression:
  name: random
  budget: 1500
  tol: 0.0
  eps: 1.0e-08
exploration:
  name: none
  scale: 0.1
  memory: 2048
  lengthscale: null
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
  stop_near_optimal: false
  objective: return
  gamma: null
