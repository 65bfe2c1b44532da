# a torchrl ValueOperator MLP as the baseline (algorithm.baseline: critic)
name: mlp
advantage: mc
hidden: [64, 64]
lr: 0.001
updates: 5
sweeps: 1
