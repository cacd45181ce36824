# Tuned defaults of `kerb train --env kerb/Traffic-v0` (see LaneKeeping-v0.yaml for the
# layout). Among 5 scripted opponents; no learnt policy drives here yet without contact
# (issue 15): this is the traffic cell of `kerb reproduce paper`.
recommended: ddac
algos:
  ddac:
    steps: 450000
    train: &protocol
      num_envs: 8
      eval_every: 50000
      eval_track: training
      eval_max_laps: 3
      keep_best: true
    env:
      track: random
      new_track_every: 2000
      pedal: true
      speed_limit_kmh: 90.0
      reward_weights: {speed_limit: 3.0}
    agent: {}
  dqn:
    steps: 1560000
    train: *protocol
    env:
      track: random
      new_track_every: 2000
      speed_limit_kmh: 90.0
      reward_weights: {speed_limit: 3.0}
    agent: {}
  dagger:
    steps: 160000
    train: {num_envs: 8, eval_every: 0, keep_best: false}
    env: {track: random, new_track_every: 500, pedal: true, speed_limit_kmh: 90.0}
    agent: {rounds: 8, round_steps: 20000}
