# `python -m kernel_rl.evaluate checkpoint=PATH [env=NAME] [eval.episodes=N] [eval.greedy=false]`
defaults:
  - evaluate_schema
  - _self_
  - kernel: rbf          # the groups a run's config has (the policy itself comes from the checkpoint)
  - critic: kernel       # before the algorithm, the algorithm before the env: as configs/train.yaml
  - compression: random
  - algorithm: batch
  - env: mountain_car    # (an env group may choose its learner)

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
