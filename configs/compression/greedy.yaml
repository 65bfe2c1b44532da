# greedy basis (kernel matching pursuit) to a residual target or the budget
name: greedy
