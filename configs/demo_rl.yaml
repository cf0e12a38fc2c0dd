# CPU-sized overlay for the RL baselines (2 cores): stack it on one of them, e.g.
#   `lasil-pyg fit --config configs/marl.yaml --config configs/demo_rl.yaml \
#        --data.cache_dir data/town_cache --run_name demo_marl`
# width 128 as the demo LASIL; 2 episodes of 50 steps per collection, every 10 updates.
trainer:
  accelerator: cpu
  max_steps: 400
  val_check_interval: 100
  limit_val_batches: 4
  log_every_n_steps: 10
  callbacks:
    - class_path: lasil_pyg.callbacks.OnPolicyRolloutCallback
      init_args:
        every_n_steps: 10
        episode_steps: 50
        n_episodes: 2
    - class_path: lasil_pyg.callbacks.ClosedLoopValidationCallback
      init_args:
        rollout_steps: 25
        starts_per_period: 1
        max_periods: 1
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
  init_args:
    hidden: 128
    minibatch_scenes: 4
data:
  cache_dir: data/town_cache
  val_max_scenes: 16
  num_workers: 0
