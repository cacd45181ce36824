# Tuned defaults of `kerb train --env kerb/LaneKeeping-v0`, per algorithm.
# Each entry is what `kerb train --algo A --env kerb/LaneKeeping-v0 --out D` uses with no
# overrides: `steps` (the budget), `train` (loop keys), `env` (env keywords) and `agent` (the
# algorithm's keys, over its config class's defaults). `evidence` names the committed result
# that measured this configuration; an entry without one has not been shown to drive.
recommended: ppo
algos:
  ddac:
    steps: 450000
    train: &protocol
      num_envs: 8
      eval_every: 50000
      eval_track: training
      eval_max_laps: 3
      keep_best: true
    env: &procedural_pedal
      track: random
      new_track_every: 2000
      pedal: true
      speed_limit_kmh: 90.0
      reward_weights: {speed_limit: 3.0}
    agent: {}
    evidence: benchmarks/results/learning_ddac_450000steps_seeds0-4.json
  ppo:
    # `kerb tune` (docs/results/tune/ppo_LaneKeeping-v0: 14 trials x 2 seeds on the validation
    # layout) found a configuration scoring 87.0 there against this one's 68.6, but on the
    # held-out tracks it lapped both with 4 of 5 seeds, this one with 5 of 5
    # (benchmarks/results/ppo_time_to_drive_LaneKeeping-v0_tuned-trial13_seeds0-4.json): kept.
    # 16 M steps instead of 12 M: 3 of 5 seeds at >= 80 km/h on both held-out tracks instead
    # of 2. Tried and not kept: cars starting at up to 100 km/h with an 88 km/h training limit
    # (ppo_time_to_drive_LaneKeeping-v0_init100-limit88_seeds0-4.json: 3 of 5, one off the road).
    steps: 16000000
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
    agent:
      hidden: [32, 32]
      activation: relu
      n_steps: 16
      epochs: 2
      minibatches: 8
      lr: 0.001
      gamma: 0.995
    evidence: benchmarks/results/ppo_time_to_drive_LaneKeeping-v0_seeds0-4.json
  dqn:
    steps: 1560000
    train: *protocol
    env: &procedural_tiles
      track: random
      new_track_every: 2000
      speed_limit_kmh: 90.0
      reward_weights: {speed_limit: 3.0}
    agent: {}
    evidence: benchmarks/results/learning_dqn_1560000steps_seeds0-4.json
  dagger:
    steps: 160000
    train: &imitation
      num_envs: 8
      eval_every: 0
      keep_best: false
    env: &apprentice
      track: random
      new_track_every: 500
      pedal: true
      speed_limit_kmh: 90.0
    agent:
      rounds: 8
      round_steps: 20000
    evidence: benchmarks/results/apprenticeship_160000labels_seeds0-2.json
  bc:
    steps: 160000
    train: *imitation
    env: *apprentice
    agent:
      rounds: 8
      round_steps: 20000
    evidence: benchmarks/results/apprenticeship_160000labels_seeds0-2.json
  irl:
    steps: 1
    train: *imitation
    env:
      track: random
      new_track_every: 2000
      pedal: true
      speed_limit_kmh: 90.0
    agent:
      iterations: 6
      iteration_steps: 200000
    evidence: benchmarks/results/irl_6iterations_200ksteps_clone.json
  drqn:
    steps: 400000
    train: *protocol
    env: *procedural_tiles
    agent: {}
  darqn:
    steps: 400000
    train: *protocol
    env: *procedural_tiles
    agent: {}
  qlearning:
    steps: 200000
    train: {num_envs: 1, eval_every: 0}
    env: {track: oval}
    agent: {}
