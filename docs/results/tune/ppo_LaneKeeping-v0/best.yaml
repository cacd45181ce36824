# The best of 14 trials of `kerb tune --algo ppo --env kerb/LaneKeeping-v0` (trial 13, score 87.0391),
# as an entry of kerb/apps/defaults/LaneKeeping-v0.yaml
ppo:
  steps: 12000000
  train:
    num_envs: 4096
    eval_every: 4000000
    eval_track: training
    eval_max_laps: 3
    keep_best: true
    best_by: speed
  env:
    track: random
    new_track_every: 2000
    pedal: true
    speed_limit_kmh: 90.0
    reward_weights:
      speed_limit: 3.0
    initial_speed_kmh: 100.0
  agent:
    hidden: [64, 64]
    activation: relu
    n_steps: 16
    epochs: 2
    minibatches: 8
    lr: 0.0017445812187159972
    gamma: 0.998
    log_std_init: 0.0
