# Algorithm 1: online GPOMDP with eligibility traces; the policy moves every `update_every` steps.
# It has no critic baseline: use it with critic=none (`algorithm=online critic=none`).
name: online
iterations: 30
gamma: 0.99
baseline: none
step: norm
delta: 1.0
beta: 0.98
update_every: 50
