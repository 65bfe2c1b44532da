# kernel ridge regression of returns on observations; pair with algorithm.baseline=critic
name: kernel
advantage: mc
ridge: 0.01
budget: 500
lengthscale: 0.3
