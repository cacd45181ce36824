# Tuned defaults of `kerb train --env kerb/LaneKeepingPixels-v0` (see LaneKeeping-v0.yaml for
# the layout). The pixel policy that drives is DAgger's (benchmarks/pixel_dagger.py): the CNN
# student sees only the 64x64 image with the speed bar, the P-controller reading the SCR
# sensors labels the student's own states. The RL entries are the paper cells' configurations,
# their budgets those of `kerb reproduce paper`.
recommended: dagger
algos:
  dqn:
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
    agent: {net: cnn, buffer_size: 50000}
  darqn:
    steps: 400000
    train: *protocol
    env: *procedural_tiles
    agent: {net: soft_attention, buffer_size: 50000}
  drqn:
    steps: 400000
    train: *protocol
    env: *procedural_tiles
    agent: {net: lstm, buffer_size: 50000}
  ddac:
    steps: 400000
    train: *protocol
    env:
      track: random
      new_track_every: 2000
      pedal: true
      speed_limit_kmh: 90.0
      reward_weights: {speed_limit: 3.0}
    agent: {net: cnn, buffer_size: 50000}
  ppo:
    # The CNN from pixels with PPO over 64 cars (rendering every car's image is the cost):
    # a measurement of pixel throughput and time to drive for the pixel issue.
    steps: 600000
    train:
      num_envs: 64
      eval_every: 200000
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
      net: cnn
      n_steps: 32
      epochs: 2
      minibatches: 4
      lr: 0.0003
      gamma: 0.995
  dagger:
    # 8 rounds of 20,000 labelled steps over 32 cars, the student warm-started from the last
    # round and fit 4 epochs per round: about 9 minutes on 2 cores (pixel_dagger_cnn_seeds0-4).
    steps: 160000
    train: {num_envs: 32, eval_every: 0, keep_best: false}
    env:
      track: random
      new_track_every: 500
      pedal: true
      speed_limit_kmh: 90.0
      speed_bar: true
    # net=soft_attention reads the speed bar (the bottom 6 rows) whole at every step, carried
    # in its attended context whatever the weights (attention_dashboard; net=cnn sees the
    # whole image anyway and ignores it): 5 of 5 seeds lap both held-out tracks with it, 2 of
    # 5 without (pixel_dagger_soft_attention_dashboard6_seeds0-4.json, ..._seeds0-4.json).
    agent:
      net: cnn
      warm_start: true
      rounds: 8
      round_steps: 20000
      regression: {epochs: 4, patience: 2}
      attention_dashboard: 6
      # net=glimpse (net=cnn and soft_attention ignore these): the first glimpse at the image's
      # centre, 4 scales of 8x8 (8 to 64 px), the speed bar read whole, and the location
      # network trained by the imitation loss through the retina (glimpse_learn: backprop;
      # REINFORCE's left the road): 2 of 5 seeds lap both held-out tracks, 3 of 5 g-track-1
      # (pixel_dagger_glimpse_centre_dashboard6_scales4_backprop_seeds0-4.json)
      glimpse_start: [0.0, 0.0]
      glimpse_scales: 4
      glimpse_dashboard: 6
      glimpse_learn: backprop
