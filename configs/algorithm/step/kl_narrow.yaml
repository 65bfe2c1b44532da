# the trust region of `kl` with the radius experiment=mountain_car_gym was measured with
defaults:
  - kl
  - _self_

max_kl: 0.1
