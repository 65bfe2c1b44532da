# @package _global_
# §4.2, Figure 5: the same portfolio problem with plain log utility as the reward (per-step log
# growth, so an episode's return is its log wealth); the paper: "this also outperforms the best
# fixed strategy". Everything else as experiment=portfolio_paper.
defaults:
  - portfolio_paper

env:
  options:
    reward: log
