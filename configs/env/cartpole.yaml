name: CartPole-v1
batch_size: ${oc.select:algorithm.env_copies,16}  # env copies: an off-policy learner's algorithm.env_copies, else 16
max_steps: 500
options: {}
eval_options: {}
