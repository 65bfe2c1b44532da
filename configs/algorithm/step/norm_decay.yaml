# delta / (1 + k / decay_steps) ** decay_power / ||d||_H
_target_: kernel_rl.optim.NormDecayStep
delta: 5.0
decay_steps: 10.0
decay_power: 1.0
