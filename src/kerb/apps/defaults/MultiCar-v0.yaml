# Tuned defaults of `kerb train --env kerb/MultiCar-v0` (see LaneKeeping-v0.yaml for the
# layout): self-play, one shared policy at the wheel of every learnt car, 8 cars per track,
# every car a sub-environment (num_envs = groups x 8). Lane keeping's PPO default otherwise;
# not yet shown to drive 8 cars together without contact (issue 15).
recommended: ppo
algos:
  ppo:
    steps: 12000000
    train:
      num_envs: 8192
      eval_every: 4000000
      eval_track: training
      eval_max_laps: 3
      keep_best: true
      best_by: speed
    env:
      track: random
      new_track_every: 1000
      start: random
      pedal: true
      speed_limit_kmh: 90.0
      reward_weights: {speed_limit: 3.0}
    agent:
      hidden: [32, 32]
      activation: relu
      n_steps: 16
      epochs: 2
      minibatches: 8
      lr: 0.001
      gamma: 0.995
