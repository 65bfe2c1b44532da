# f plus a linear map of the normalised observation (§5's semi-parametric policy with no hidden
# layer), the map stepped by its own Adam at parametric_lr: near one state (a balance point) a
# feedback law is about linear in the state, a direction an RBF design there barely spans.
defaults:
  - kernel
  - _self_

parametric_hidden: []
