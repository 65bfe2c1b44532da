# Local parallel jobs: `python train.py -m hydra/launcher=joblib_local seed=0,1,2`
defaults:
  - joblib
n_jobs: 2
