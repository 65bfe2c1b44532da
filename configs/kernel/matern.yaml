name: matern
lengthscale: 0.3
nu: 2.5
