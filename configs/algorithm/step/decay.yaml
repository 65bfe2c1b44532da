# eta / (1 + k / decay_steps) ** decay_power
_target_: kernel_rl.optim.DecayStep
eta: 1.0
decay_steps: 10.0
decay_power: 1.0
