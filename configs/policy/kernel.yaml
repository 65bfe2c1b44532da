# f alone: sigmoid for 2 actions, softmax for more, Gaussian for boxes.
head: auto
capacity: 2000
normalize: bounds
init_log_std: 0.0
parametric_hidden: []
backend: dense     # dense | tree | auto (kernel sums, §3.2)
atol: 1.0e-04
