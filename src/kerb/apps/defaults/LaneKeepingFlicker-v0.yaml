# Tuned defaults of `kerb train --env kerb/LaneKeepingFlicker-v0` (see LaneKeeping-v0.yaml for
# the layout). The POMDP: each observation is blanked with probability 0.5; a recurrent core
# carries the last real frame.
recommended: drqn
algos:
  drqn:
    steps: 400000
    train: &protocol
      num_envs: 8
      eval_every: 50000
      eval_track: training
      eval_max_laps: 3
      keep_best: true
    env: &procedural_tiles
      track: random
      new_track_every: 2000
      speed_limit_kmh: 90.0
      reward_weights: {speed_limit: 3.0}
    agent: {}
    evidence: benchmarks/results/partial_observability_400000steps_seeds0-4.json
  dqn:
    steps: 400000
    train: *protocol
    env: *procedural_tiles
    agent: {}
    evidence: benchmarks/results/partial_observability_400000steps_seeds0-4.json
  ddac:
    steps: 400000
    train: *protocol
    env:
      track: random
      new_track_every: 2000
      pedal: true
      speed_limit_kmh: 90.0
      reward_weights: {speed_limit: 3.0}
    agent: {net: lstm}
