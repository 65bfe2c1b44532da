# the trust region of `kl` annealed: the radius max_kl / (1 + k / decay_steps) ** decay_power at step k
defaults:
  - kl
  - _self_

_target_: kernel_rl.optim.KLDecayStep
decay_steps: 10.0
decay_power: 1.0
