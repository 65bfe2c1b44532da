# f alone: sigmoid for 2 actions, softmax for more, Gaussian for boxes.
