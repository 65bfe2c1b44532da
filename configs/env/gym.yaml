# Any gymnasium id with a 1-D Box observation: `python train.py env=gym env.name=LunarLander-v3`
# (its gym.make arguments under +env.options.<name>=...). max_steps: the steps per env copy in each
# batch and of an evaluation episode (the id's own time limit ends its episodes).
name: ???
batch_size: ${oc.select:algorithm.env_copies,16}  # env copies: an off-policy learner's algorithm.env_copies, else 16
max_steps: 500
options: {}
eval_options: {}
