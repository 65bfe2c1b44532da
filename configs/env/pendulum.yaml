name: Pendulum-v1
batch_size: 16
max_steps: 200
options: {}
eval_options: {}
