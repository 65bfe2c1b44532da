# @package _global_
# The test size: a run of seconds that still goes through every part (`python train.py debug=tiny`).
env:
  batch_size: 4
  max_steps: 60
eval:
  episodes: 2
logger:
  progress: false
plots: false
