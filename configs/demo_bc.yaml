# Demo behaviour cloning on the synthetic town.
# CPU-sized (2 cores, a few minutes): width 128, batches of 4 whole scenes (the town has
# ~100 vehicles at once; a 60 m crop held ~5), 400 steps, rollouts every 50 steps.
# `lasil-pyg fit --config configs/demo_bc.yaml --data.cache_dir data/town_cache`
seed_everything: 0
trainer:
  accelerator: cpu
  devices: 1
  max_steps: 400
  val_check_interval: 100
  check_val_every_n_epoch: null
  limit_val_batches: 4
  log_every_n_steps: 10
  gradient_clip_val: 10.0
  callbacks:
    - class_path: lasil_pyg.callbacks.ClosedLoopValidationCallback
      init_args:
        rollout_steps: 25
        starts_per_period: 1
        max_periods: 1
    - class_path: lasil_pyg.callbacks.TrajectoryFigureCallback
      init_args:
        every_n_validations: 2
    - class_path: lasil_pyg.callbacks.RolloutAnimationCallback
      init_args:
        every_n_validations: 4
        rollout_steps: 25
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
    hidden: 128
    latent_dim: 8
    num_layers: 1
    conv: egat
    lr: 3.0e-4
    vae_lambda: 1.0
    origin_noise_std: 2.0
    project: true
    lqr: true
    sample: true
    buffer_capacity: 500
    learner_batch_size: 2
data:
  cache_dir: data/town_cache
  batch_size: 4
  crop_radius: null
  max_agents: null
  val_stride: 25
  val_max_scenes: 16
  num_workers: 0
