# f alone: sigmoid for 2 actions, softmax for more, Gaussian for boxes.
head: auto
capacity: 2000
normalize: bounds
init_log_std: 0.0
parametric_hidden: []
