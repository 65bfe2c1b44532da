# §5: f plus a small MLP, the MLP stepped by Adam from the same surrogate.
defaults:
  - kernel
  - _self_

parametric_hidden: [32]
