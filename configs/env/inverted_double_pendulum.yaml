# gymnasium[mujoco] (pip install -e ".[bench]")
# The learner: algorithm=sac, chosen on training seeds 0-2 (greedy return 507.4 / 483.3 / 752.2 at
# 20k env steps, reports/sac_ablation/adam; the on-policy batch learner 330 at 48k and 235 at
# 144k, the seeds' means, docs/measurements.md's lever table). `algorithm=batch` replaces it.
# The actor: f + a linear part (policy=kernel_linear), chosen on the same seeds at 20k: 9358.9 /
# 9359.5 / 8459.5 with the part at policy.parametric_lr 1e-3 (IQM 9059.3,
# reports/sac_ablation/linear_parametric_lr; 7506.0 / 1166.2 / 3847.2 at 3e-4,
# reports/sac_ablation/linear), against f alone's above; tied on the other suite tasks, which
# keep f alone. `policy=kernel` replaces it.
defaults:
  - override /algorithm@_global_.algorithm: sac
  - override /policy@_global_.policy: kernel_linear

name: InvertedDoublePendulum-v5
batch_size: ${oc.select:algorithm.env_copies,16}  # env copies: an off-policy learner's algorithm.env_copies, else 16
max_steps: 1000
options: {}
eval_options: {}
