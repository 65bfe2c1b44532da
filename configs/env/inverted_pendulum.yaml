# gymnasium[mujoco] (pip install -e ".[bench]")
name: InvertedPendulum-v5
batch_size: 16
max_steps: 1000
options: {}
eval_options: {}
