# DQN with a kernel Q-function (off-policy, discrete actions): every transition in a replay
# buffer, TorchRL's DQNLoss maths with SB3's Huber loss (kernel_rl/objectives/dqn.py), Q(s, .) the
# softmax head's logits: f on landmarks of the replay states (plus a linear part with
# policy=kernel_linear), moved along the captured functional gradient of the TD loss, and a target
# copy of it; the collector acts epsilon-greedily (kernel_rl/run/learners/dqn.py; the shared
# part: offpolicy.py). Defaults as Stable-Baselines3's DQN; it reads no critic or compression group.
defaults:
  - direction: vanilla   # (actor_update=functional) the gradient projected onto the landmarks
  - step: kl             # (actor_update=functional) a closed-form KL cap on the softmax of Q
  - override /critic@_global_.critic: none
  - override /compression@_global_.compression: none
  - _self_

name: dqn
iterations: 100        # collected batches of env.batch_size x train_freq steps
total_steps: null       # env steps to train, replacing iterations (whole collections of them)
gamma: 0.99
basis: landmarks       # k-means++ seeding of the replay states, redrawn every refresh_every steps
basis_size: 256
regularization: 0.0    # (actor_update=functional) lambda of the norm penalty (eq. 2)
buffer_size: 1000000
memmap: false          # true: the buffer on disk under the run directory (LazyMemmapStorage)
learning_starts: 100   # env steps before the first gradient step
batch_size: 32
utd: 0.25              # gradient steps per env step (SB3: gradient_steps / train_freq)
tau: 1.0               # the target's update: Q' <- (1 - tau) Q' + tau Q (1: a copy)
target_update_interval: 2500  # gradient steps between them (SB3's 10000 env steps at utd 0.25)
exploration_fraction: 0.1     # eps falls linearly over this share of the run's env steps ...
exploration_initial_eps: 1.0  # ... from this ...
exploration_final_eps: 0.05   # ... to this
loss_function: smooth_l1      # smooth_l1 (Huber, SB3's) | l2 (TorchRL's DQNLoss default)
double: false                 # true: Double DQN's target, the online Q choosing the action at s'
actor_update: adam     # adam (on f's coefficients) | functional (algorithm.direction and .step) | none (f held at 0)
actor_lr: 3.0e-3
refresh_every: 5000    # env steps between landmark draws (f projected onto the new ones)
env_copies: 1          # env.batch_size where the env group leaves it to the learner (one, as SB3's)
train_freq: 4          # env steps per env copy per collection, episodes running on
step:
  max_kl: 0.01
  line_search_steps: 0
