# kerb run: kerb train --resume DIR, kerb eval DIR and kerb render DIR read this.
kerb_version: 0.2.0
config_format: 2
train:
  algo: dagger
  env_id: kerb/Traffic-v0
  steps: 160000
  seed: 0
  num_envs: 8
  env_kwargs:
    new_track_every: 500
    opponent_speed_kmh:
    - 54.0
    - 72.0
    pedal: true
    speed_limit_kmh: 90.0
    track: random
  eval_every: 0
  eval_episodes: 1
  eval_track: test
  eval_max_laps: 3
  keep_best: false
  best_by: return
  checkpoint_every: 0
  checkpoint_every_s: 60.0
  keep_checkpoints: 3
  log_every: 1000
  time_limit_s: 0.0
  torch_threads: 1
agent:
  seed: 0
  device: auto
  expert: pcontroller
  rounds: 8
  round_steps: 20000
  schedule: linear
  decay: 0.5
  regression:
    hidden:
    - 64
    - 64
    lr: 0.001
    batch_size: 256
    epochs: 30
    val_fraction: 0.1
    patience: 4
    seed: 0
    weight_decay: 0.0
    min_delta: 0.0
