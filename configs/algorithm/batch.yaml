# §3: batch functional REINFORCE, a fixed step in RKHS norm.
name: batch
iterations: 30
gamma: 0.99
returns: reward_to_go
baseline: mean
step: norm
delta: 5.0
regularization: 0.0
reuse_batches: 0
importance: self_normalized
