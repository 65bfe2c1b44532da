# The paper's Mountain Car (§4.1): 2 actions, -1 out of the back, +1 at the top. Training: half
# of the batch starts at the standard point (-0.5, 0), half anywhere in the state space (from the
# fixed start alone a random policy meets no reward in 400 steps); evaluation: (-0.5, 0).
name: mountain_car
batch_size: 256
max_steps: 400      # the episode's time limit and the collector's horizon
options:
  num_actions: 2
  shaping: 0.0                       # c of the potential-based energy shaping (training only)
  shaping_gamma: ${algorithm.gamma}  # the shaping's discount follows the learner's
  start: mixed
  back: penalty
  reward: paper
eval_options:
  start: fixed
