# greedy basis (kernel matching pursuit) to a residual target or the budget
name: greedy
budget: 1500
tol: 0.0
eps: 1.0e-08
