# `python -m kernel_rl.evaluate checkpoint=PATH [env=NAME] [eval.episodes=N] [eval.greedy=false]`
defaults:
  - evaluate_schema
  - _self_
  - env: mountain_car

checkpoint: ???
seed: 0
device: cpu
eval:
  episodes: 100
  greedy: true
  seed: 12345

hydra:
  run:
    dir: outputs/eval/${now:%Y-%m-%d}/${now:%H-%M-%S}
  job:
    chdir: false
