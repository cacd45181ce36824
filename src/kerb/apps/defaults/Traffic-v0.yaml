# Tuned defaults of `kerb train --env kerb/Traffic-v0` (see LaneKeeping-v0.yaml for the
# layout). Among 5 scripted opponents whose target speeds are drawn in 60-80% of the 90 km/h
# limit (54-72 km/h), the traffic target of issue 15. The recommended driver is DAgger from
# the P-controller over the traffic observations (lane keeping's 29 values and the opponents
# sensor); `ddac` is the traffic cell of `kerb reproduce paper`.
recommended: dagger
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
      opponent_speed_kmh: [54.0, 72.0]
    agent: {}
  ppo:
    # LaneKeeping's PPO default among 5 opponents (not tuned for traffic: a measurement of
    # throughput and time to drive for the traffic issue, not a traffic driver).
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
      new_track_every: 1000
      pedal: true
      speed_limit_kmh: 90.0
      reward_weights: {speed_limit: 3.0}
      opponent_speed_kmh: [54.0, 72.0]
    agent:
      hidden: [32, 32]
      activation: relu
      n_steps: 16
      epochs: 2
      minibatches: 8
      lr: 0.001
      gamma: 0.995
  dqn:
    steps: 1560000
    train: *protocol
    env:
      track: random
      new_track_every: 2000
      speed_limit_kmh: 90.0
      reward_weights: {speed_limit: 3.0}
      opponent_speed_kmh: [54.0, 72.0]
    agent: {}
  dagger:
    steps: 160000
    train: {num_envs: 8, eval_every: 0, keep_best: false}
    env:
      track: random
      new_track_every: 500
      pedal: true
      speed_limit_kmh: 90.0
      opponent_speed_kmh: [54.0, 72.0]
    agent: {rounds: 8, round_steps: 20000}
    evidence: benchmarks/results/traffic_driver_dagger_seeds0-4.json
