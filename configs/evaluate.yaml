# `python -m kernel_rl.evaluate checkpoint=PATH [env=NAME] [eval.episodes=N] [eval.greedy=false]`
defaults:
  - evaluate_schema
  - _self_
  - env: mountain_car
  - kernel: rbf          # the groups a run's config has (the policy itself comes from the checkpoint)
  - algorithm: batch
  - critic: kernel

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
