# Behaviour cloning baseline (no VAE, no augmentation; no learner rollouts needed).
# Paper hyper-parameters (LASIL, CVPR 2024): EGAT width 512, one conv layer, latent 8,
# Adam lr 3e-4, lambda = 1, batches of 4 whole-network scenes (about 500 agents each).
# GPU-sized: `lasil-pyg fit --config configs/bc.yaml --data.cache_dir CACHE`
seed_everything: 0
trainer:
  accelerator: auto
  devices: 1
  max_steps: 100000
  val_check_interval: 2000
  check_val_every_n_epoch: null
  limit_val_batches: 16
  log_every_n_steps: 50
  gradient_clip_val: 10.0
  callbacks:
    - class_path: lasil_pyg.callbacks.ClosedLoopValidationCallback
      init_args:
        rollout_steps: 50
        starts_per_period: 2
        max_periods: 4
    - class_path: lasil_pyg.callbacks.TrajectoryFigureCallback
      init_args:
        every_n_validations: 5
    - class_path: lasil_pyg.callbacks.RolloutAnimationCallback
      init_args:
        every_n_validations: 5
        rollout_steps: 50
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        monitor: val/policy_nll
        mode: min
        save_top_k: 1
        save_last: true
        filename: best-{step}
model:
  class_path: lasil_pyg.models.LASILModule
  init_args:
    variant: bc
    hidden: 512
    latent_dim: 8
    num_layers: 1
    conv: egat
    lr: 3.0e-4
    vae_lambda: 1.0
    origin_noise_std: 2.0
    project: true
    lqr: true
    sample: true
    buffer_capacity: 2000
    learner_batch_size: 4
data:
  cache_dir: data/cache
  batch_size: 4
  crop_radius: null
  max_agents: null
  val_stride: 25
  val_max_scenes: 64
  num_workers: 2
