# Gymnasium's Mountain Car: 3 actions, wall at the back, -1 per step, start x ~ U[-0.6, -0.4].
name: mountain_car
batch_size: 32
max_steps: 200
options:
  num_actions: 3
  shaping: 0.0                       # c of the potential-based energy shaping (training only)
  shaping_gamma: ${algorithm.gamma}  # the shaping's discount follows the learner's
  start: uniform
  back: wall
  reward: gym
eval_options: {}
