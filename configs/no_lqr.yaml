# Ablation 'w/o LQR': LASIL, simulator without LQR smoothing (training rollouts and evaluation).
# An overlay: stack it on the base config, everything else comes from lasil.yaml:
#   `lasil-pyg fit --config configs/lasil.yaml --config configs/no_lqr.yaml --data.cache_dir CACHE`
# (the run folder is named after the last --config: runs/no_lqr/).
model:
  lqr: false
