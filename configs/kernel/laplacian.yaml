name: laplacian
lengthscale: 0.3
