name: Pendulum-v1
batch_size: 64   # env copies: 64 chosen on training seeds 0-2 over 16 and 32 (reports/levers/copies64.md, copies32.md)
max_steps: 200
options: {}
eval_options: {}
