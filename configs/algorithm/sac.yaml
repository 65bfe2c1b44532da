# SAC with a kernel actor (off-policy): every transition in a replay buffer, TorchRL's SACLoss
# maths on stacked twin Q-networks and the temperature (kernel_rl/objectives/sac.py), f on
# landmarks of the replay states moved along the captured functional gradient of SAC's actor objective (kernel_rl/run/learners/sac.py; the
# shared part: offpolicy.py).
# Defaults as rl-zoo3's SAC where it has one; it reads no critic or compression group.
defaults:
  - direction: vanilla   # (actor_update=functional) the gradient projected onto the landmarks
  - step: kl             # (actor_update=functional) a closed-form KL cap on the Gaussian mean
  - override /critic@_global_.critic: none
  - override /compression@_global_.compression: none
  - _self_

name: sac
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
tau: 0.005             # the target Q-networks' soft update
lr: 3.0e-4             # the critics', the temperature's and the log-std's Adam
hidden: [256, 256]
alpha_init: 1.0
target_entropy: auto   # auto: minus the action dimension
actor_update: adam     # adam (on f's coefficients) | functional (algorithm.direction and .step) | none (f held at 0)
actor_lr: 3.0e-3
refresh_every: 5000    # env steps between landmark draws (f projected onto the new ones)
env_copies: 1          # env.batch_size where the env group leaves it to the learner (one, as SB3's)
train_freq: null       # env steps per env copy per collection, episodes running on (null: env.max_steps, reset each)
                       # null chosen on training seeds 0-2 at 20k against train_freq=1: Pendulum-v1 -146.8 / -144.3 /
                       # -147.4 against -147.0 / -150.0 / -147.3, InvertedDoublePendulum-v5 (f + linear) 9358.9 /
                       # 9359.5 / 8459.5 against 9359.5 / 9359.7 / 2750.7 (reports/sac_ablation/train_freq_1)
compile: false         # true: the critic ensembles through torch.compile (eager where unavailable)
step:
  max_kl: 0.01
  line_search_steps: 0
