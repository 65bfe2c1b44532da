# a torchrl ValueOperator MLP; pair with algorithm.baseline=critic
name: mlp
advantage: mc
hidden: [64, 64]
lr: 0.001
updates: 5
