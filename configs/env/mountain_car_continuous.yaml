name: MountainCarContinuous-v0
batch_size: 16
max_steps: 999
options: {}
eval_options: {}
