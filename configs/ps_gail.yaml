# PS-GAIL: IPPO on the reward of a discriminator between expert and learner (state, action) pairs.
# The paper's RL baseline (supplement), one policy and one critic shared by all vehicles,
# trained with IPPO (TorchRL's ClipPPOLoss + GAE) in closed-loop episodes without on-road
# projection and LQR. GPU-sized (EGAT width 512 as LASIL):
#   `lasil-pyg fit --config configs/ps_gail.yaml --data.cache_dir CACHE`
# CPU-sized: stack configs/demo_rl.yaml on it (width 128, cpu).
seed_everything: 0
trainer:
  accelerator: auto
  devices: 1
  max_steps: 100000
  val_check_interval: 2000
  check_val_every_n_epoch: null
  limit_val_batches: 16
  log_every_n_steps: 50
  gradient_clip_val: 0.5
  callbacks:
    # new on-policy episodes every 20 PPO updates: 8 episodes of 50 steps (20 s)
    - class_path: lasil_pyg.callbacks.OnPolicyRolloutCallback
      init_args:
        every_n_steps: 20
        episode_steps: 50
        n_episodes: 8
    - class_path: lasil_pyg.callbacks.ClosedLoopValidationCallback
      init_args:
        rollout_steps: 50
        starts_per_period: 2
        max_periods: 4
    # best = closed-loop validation position RMSE (the RL policy trains only its first future
    # step, so its expert NLL over the 10-step future says little); evaluation uses last.ckpt
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        monitor: val_closed/pos_rmse
        mode: min
        save_top_k: 1
        save_last: true
        filename: best-{step}
model:
  class_path: lasil_pyg.models.rl_module.RLModule
  init_args:
    variant: ps_gail
    hidden: 512
    num_layers: 1
    conv: egat
    lr: 3.0e-4
    disc_lr: 3.0e-4
    gamma: 0.99
    gae_lambda: 0.95
    clip_epsilon: 0.2
    entropy_coeff: 0.01
    minibatch_scenes: 16
    origin_noise_std: 2.0
data:
  cache_dir: data/cache
  batch_size: 4
  crop_radius: null
  max_agents: null
  val_stride: 25
  val_max_scenes: 64
  num_workers: 2
