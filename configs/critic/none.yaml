name: none
advantage: mc   # the Monte Carlo return minus algorithm.baseline
