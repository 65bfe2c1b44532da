# a torchrl ValueOperator MLP as the baseline (algorithm.baseline: critic)
name: mlp
advantage: mc
sweeps: 1
