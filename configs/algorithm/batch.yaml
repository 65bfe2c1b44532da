# §3: batch functional policy gradient. The defaults are the best row of the ablation in
# reports/README.md: the natural functional gradient (§2.2) solved on a basis of kernels, a KL
# trust-region step, and (with the default critic=kernel) GAE advantages from a kernel value
# function fitted on the batch (§5). The paper's own update is
# algorithm/direction=vanilla algorithm.basis=samples algorithm/step=norm critic=none.
defaults:
  - direction: natural   # algorithm/direction=vanilla | natural
  - step: kl             # algorithm/step=constant | decay | norm | norm_decay | norm_decay_narrow | kl | kl_wide | kl_narrow | kl_decay | kl_adaptive
  - _self_

name: batch
iterations: 8
gamma: 0.98
returns: reward_to_go
baseline: null         # none | mean | reference (input-driven: minus the env's reference_reward returns) | critic; null: critic with a critic group option, else mean
episodes: all          # every complete episode of a collector row (first: only the first)
normalize_advantage: false  # standardise the advantages over the batch
entropy_coef: 0.0      # an entropy bonus in the surrogate
basis: auto            # samples (g itself, O(N^2)) | batch (random visited points) | landmarks (k-means++) | grid | auto
basis_size: 625
reject_worse: true     # undo a step after which the batch's return fell beyond its noise (z < -1)
regularization: 0.0
reuse_batches: 0
importance: self_normalized  # none | plain | clip | self_normalized (per trajectory) | per_step
importance_clip: 10.0  # the clip level of importance=clip
epochs: 1              # trust-region steps per batch (> 1: a KL step and importance=per_step)
max_total_kl: 1.0      # the epochs' mean KL from the policy the batch's first step started from
