# The stochastic-volatility portfolio (§4.2): a two-month window of 42 trading days.
name: portfolio
batch_size: 64
max_steps: 42
options:
  dt: 0.003968253968253968   # 1/252 year
  window: 0.16666666666666666
  # where the investor starts (and the constrained baselines with it): 1.0, because under the
  # paper's mu = 1.03 and v_hat = 0.3 the log-optimal (Merton) fraction mu / v is above 1 on most
  # days, so every sensible strategy sits at the top level; from 0.5 the agent would pay five
  # steps of +0.1 that a buy-and-hold started at 1.0 does not
  initial_position: 1.0
eval_options: {}
