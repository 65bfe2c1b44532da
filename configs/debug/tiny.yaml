# @package _global_
# The test size: a run of seconds that still goes through every part (`python train.py debug=tiny`).
env:
  batch_size: 4
  max_steps: 60
algorithm:
  iterations: 3   # of 240 env steps: seconds for every learner (an off-policy one: 720 gradient steps)
eval:
  episodes: 2
logger:
  progress: false
plots: false
