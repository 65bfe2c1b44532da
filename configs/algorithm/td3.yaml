# TD3 with a kernel actor (off-policy, deterministic): every transition in a replay buffer,
# TorchRL's TD3Loss maths on stacked twin Q-networks and the target policy smoothing
# (kernel_rl/objectives/td3.py), f on landmarks of the replay states moved along the captured functional gradient of TD3's actor objective every
# policy_delay-th step (kernel_rl/run/learners/td3.py; the shared part: offpolicy.py).
# Defaults as Stable-Baselines3's TD3; it reads no critic or compression group.
defaults:
  - direction: vanilla   # (actor_update=functional) the gradient projected onto the landmarks
  - step: kl             # (actor_update=functional) a closed-form KL cap on the Gaussian mean
  - override /critic@_global_.critic: none
  - override /compression@_global_.compression: none
  - _self_

name: td3
iterations: 100        # collected batches of env.batch_size x env.max_steps steps
total_steps: null       # env steps to train, replacing iterations (whole collections of them)
gamma: 0.99
basis: landmarks       # k-means++ seeding of the replay states, redrawn every refresh_every steps
basis_size: 256
regularization: 0.0    # (actor_update=functional) lambda of the norm penalty (eq. 2)
buffer_size: 1000000
memmap: false          # true: the buffer on disk under the run directory (LazyMemmapStorage)
learning_starts: 100   # env steps before the first gradient step
batch_size: 256
utd: 1.0               # gradient steps per env step
tau: 0.005             # the targets' soft update (critics and the target actor's f)
lr: 1.0e-3             # the critics' and any parametric part's Adam
hidden: [400, 300]
policy_noise: 0.2      # target policy smoothing: N(0, 0.2^2) added to the target action
noise_clip: 0.5        # ... clipped to +-0.5 (the action's units)
policy_delay: 2        # critic steps per actor (and target) step
exploration_noise: 0.1 # pre-tanh std of the collector's Gaussian around the actor's mode
actor_update: adam     # adam (on f's coefficients) | functional (algorithm.direction and .step) | none (f held at 0)
actor_lr: 3.0e-3
refresh_every: 5000    # env steps between landmark draws (f projected onto the new ones)
env_copies: 1          # env.batch_size where the env group leaves it to the learner (one, as SB3's)
train_freq: null       # env steps per env copy per collection, episodes running on (null: env.max_steps, reset each)
compile: false         # true: the critic ensembles through torch.compile (eager where unavailable)
step:
  max_kl: 0.01
  line_search_steps: 0
