# gymnasium[mujoco] (pip install -e ".[bench]")
# The learner: algorithm=sac, chosen on training seeds 0-2 (greedy return 1000 on all three at 20k
# env steps, reports/sac_ablation/adam; the on-policy batch learner 476 at 48k, 1000 at 144k,
# reports/levers/kldecay_ip.md). `algorithm=batch` on the command line replaces it.
defaults:
  - override /algorithm@_global_.algorithm: sac

name: InvertedPendulum-v5
batch_size: ${oc.select:algorithm.env_copies,16}  # env copies: an off-policy learner's algorithm.env_copies, else 16
max_steps: 1000
options: {}
eval_options: {}
