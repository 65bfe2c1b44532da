name: MountainCarContinuous-v0
# 4 copies: 36 iterations of 4 x 999 steps in 144k env steps; 16 copies gave 9 (greedy return
# at 144k on training seeds 0-2: 16 copies -20 / -1 / -3, 4 copies 90 / 63 / 91; seeds 3-4:
# -83 / 92; reports/levers/bonus_4_copies.md, reports/levers/bonus.md)
batch_size: ${oc.select:algorithm.env_copies,4}  # env copies: an off-policy learner's algorithm.env_copies, else 4
max_steps: 999
options: {}
eval_options: {}
