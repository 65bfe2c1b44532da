name: Acrobot-v1
batch_size: 16
max_steps: 500
options: {}
eval_options: {}
