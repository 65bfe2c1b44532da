# Algorithm 1: online GPOMDP with eligibility traces; the policy moves every `update_every` steps.
# It has no critic baseline (critic=none is its default here).
defaults:
  - direction: vanilla
  - step: norm
  - override /critic@_global_.critic: none
  - _self_

name: online
iterations: 30
gamma: 0.99
basis: samples    # each step's kernels are its own visited points
basis_size: 500
regularization: 0.0  # lambda of the norm penalty (eq. 2): each step shrinks f by 1 - eta lambda
step:
  delta: 1.0
trace_decay: 0.98   # the eligibility traces decay (beta of Algorithm 1)
update_every: 50
