# Ablation 'w/o projection': LASIL, simulator without road projection (training rollouts and
# evaluation). An overlay: stack it on the base config, everything else comes from lasil.yaml:
#   `lasil-pyg fit --config configs/lasil.yaml --config configs/no_projection.yaml \
#      --data.cache_dir CACHE`
# (the run folder is named after the last --config: runs/no_projection/).
model:
  project: false
