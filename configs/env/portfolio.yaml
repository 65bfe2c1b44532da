# The stochastic-volatility portfolio (§4.2): a two-month window of 42 trading days.
name: portfolio
batch_size: 64
max_steps: 42
options:
  dt: 0.003968253968253968   # 1/252 year
  window: 0.16666666666666666
  initial_position: 0.5
eval_options: {}
