# Algorithm 1: online GPOMDP with eligibility traces; the policy moves every `update_every` steps.
# It has no critic baseline: use it with critic=none (`algorithm=online critic=none`).
defaults:
  - direction: vanilla
  - step: norm
  - _self_

name: online
iterations: 30
gamma: 0.99
baseline: none
basis: samples    # each step's kernels are its own visited points
basis_size: 500
reject_worse: false
step:
  delta: 1.0
trace_decay: 0.98   # the eligibility traces decay (beta of Algorithm 1)
update_every: 50
