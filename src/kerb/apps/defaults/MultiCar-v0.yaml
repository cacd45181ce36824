# Tuned defaults of `kerb train --env kerb/MultiCar-v0` (see LaneKeeping-v0.yaml for the
# layout): one shared policy at the wheel of every learnt car, 8 cars per track, every car a
# sub-environment (num_envs = groups x 8). The recommended driver is DAgger from the convoy
# demonstrator (the traffic driver on the centre line: IDM following at 1.5 s + 5 m, never
# passing, its curves left to the P-controller's speed plan), the student at the wheel of all
# 8 cars of 2 groups starting in single file, 40 s per track and episode (with 10 s episodes
# from standstill the labels never went past 89 km/h and a student that overshot on a long
# straight had never been told to brake there). PPO is lane keeping's PPO default over 1,024
# groups (self-play from scratch; it does not drive 8 cars together without contact yet).
# Evidence: 5 of 5 seeds drive all 8 cars 3 laps of both held-out tracks, 4 contacts in 635 km.
recommended: dagger
algos:
  dagger:
    steps: 360000
    train: {num_envs: 16, eval_every: 0, keep_best: false}
    env:
      track: random
      new_track_every: 2000
      tracks_at_once: 1
      start: random
      grid: single_file
      pedal: true
      speed_limit_kmh: 90.0
    agent:
      expert: convoy
      rounds: 12
      round_steps: 30000
      regression: {hidden: [128, 128]}
    evidence: benchmarks/results/multicar_selfplay_dagger_seeds0-4.json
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
