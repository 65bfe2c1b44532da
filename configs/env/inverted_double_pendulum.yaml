# gymnasium[mujoco] (pip install -e ".[bench]")
# The learner: algorithm=sac, chosen on training seeds 0-2 (greedy return 507.4 / 483.3 / 752.2 at
# 20k env steps, reports/sac_ablation/adam; the on-policy batch learner 330 at 48k and 235 at
# 144k, the seeds' means, docs/measurements.md's lever table). `algorithm=batch` replaces it.
defaults:
  - override /algorithm@_global_.algorithm: sac

name: InvertedDoublePendulum-v5
batch_size: ${oc.select:algorithm.env_copies,16}  # env copies: an off-policy learner's algorithm.env_copies, else 16
max_steps: 1000
options: {}
eval_options: {}
