# delta / ||d||_H: a step of length delta in H
_target_: kernel_rl.optim.NormStep
delta: 5.0
