# the decaying RKHS-norm step with the radius the portfolio experiments were measured with
defaults:
  - norm_decay
  - _self_

delta: 2.0
