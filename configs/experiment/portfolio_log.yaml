# @package _global_
# §4.2, Figure 5: the same portfolio problem with plain log utility as the reward (per-step log
# growth, so an episode's return is its log wealth); the paper: "this also outperforms the best
# fixed strategy". The learner of experiment=portfolio_paper, with reward-to-go weights (each
# step's log growth depends only on the positions before it) minus the reference's reward-to-go.
defaults:
  - portfolio_paper

env:
  options:
    reward: log
algorithm:
  returns: reward_to_go
