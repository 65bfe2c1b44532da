# The paper's Mountain Car (§4.1): 2 actions, -1 out of the back, +1 at the top. Training uses
# exploring starts over the state space; evaluation starts at the standard point (-0.5, 0).
name: mountain_car
batch_size: 32
max_steps: 400
options:
  num_actions: 2
  start: state_space
  back: penalty
  reward: paper
eval_options:
  start: fixed
