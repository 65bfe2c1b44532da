# The learner: algorithm=sac, chosen on training seeds 0-2 (greedy return -146.2 at 20k env steps,
# reports/sac_ablation/adam; the on-policy batch learner -172 at 38.4k and -173 at 115k,
# reports/levers/copies64.md). `algorithm=batch` (or any other) on the command line replaces it.
defaults:
  - override /algorithm@_global_.algorithm: sac

name: Pendulum-v1
# env copies follow the learner: an off-policy one's algorithm.env_copies (1), else 64 (the batch
# learner's, chosen on training seeds 0-2 over 16 and 32: reports/levers/copies64.md, copies32.md)
batch_size: ${oc.select:algorithm.env_copies,64}
max_steps: 200
options: {}
eval_options: {}
