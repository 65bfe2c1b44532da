# f alone: sigmoid for 2 actions, softmax for more, Gaussian for boxes.
head: auto
capacity: 2000
normalize: null    # bounds | auto (unbounded dimensions from the first batch) | none; null: the learner's (sac: auto, else bounds)
init_log_std: 0.0
state_log_std: false  # Gaussian head: the log-std a second RKHS output per action dimension (about init_log_std's learned offset)
mean_bound: 3.0   # Gaussian head: pre-tanh mean c tanh(f / c), so f cannot saturate the tanh
parametric_hidden: null  # a parametric part added to f (§5): null none, [] a linear map, [32] an MLP's hidden widths
backend: dense     # dense | tree | grid | auto (kernel sums, §3.2)
atol: 1.0e-04     # allowed error per unit of sum|a| (tree, grid, auto; dense is exact)
tol: 0.0          # or: allowed absolute error in f (then set atol=0)
rtol: 0.0         # or: a relative RMS error of f to meet on the data (then set atol=0)
noise: white      # white | function (state-dependent: a random function of the state per env copy and batch)
noise_features: 256  # random Fourier features of each noise function
noise_lengthscale: null  # the noise functions' lengthscale, normalised units (null: the kernel's)
noise_correlation: 1.0   # the share of each step's noise variance that is the function (the rest white)
