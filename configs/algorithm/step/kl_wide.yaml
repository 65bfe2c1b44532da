# the trust region of `kl` with the radius the paper's Mountain Car rows were measured with
defaults:
  - kl
  - _self_

max_kl: 0.5
