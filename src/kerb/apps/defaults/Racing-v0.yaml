# Tuned defaults of `kerb train --env kerb/Racing-v0` (see LaneKeeping-v0.yaml for the layout).
# Racing: no speed limit, the reward is progress per unit time (kerb.envs.rewards.RACING_WEIGHTS),
# leaving the road ends the episode. The racer is DAgger from the racing-line driver in TORCS's
# car1-stock1 (the car of TORCS's SCR bridge): 4-6% behind berniw where it laps real TORCS;
# PPO from scratch (below) learns to go fast and leave the road.
recommended: dagger
algos:
  ppo:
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
    agent:
      hidden: [32, 32]
      activation: relu
      n_steps: 16
      epochs: 2
      minibatches: 8
      lr: 0.001
      gamma: 0.995
  dagger:
    # DAgger from the racing-line driver (kerb.agents.racing_line: it knows each circuit's map
    # and plans for the car's grip; the student reads only SCR sensors, without wheelSpinVel
    # and rpm, whose readings at wheel slip differ in TORCS: with them a student lapped
    # g-track-1 in 65 s in kerb and 79 s in TORCS, without them 68 and 69), 10 rounds of 40,000
    # labelled steps over 8 cars on 4 procedural circuits at once, each driven 60 s (3,000
    # steps) so that the cars reach racing speeds; 128x128 regression network. Trial runs (not
    # kept): circuits redrawn every 10 s lapped g-track-1 in one of two seeds; 10-16 m wide
    # circuits or starts at up to 150 km/h lapped nothing. Evidence:
    # benchmarks/results/torcs_racer_seeds0-2.json.
    steps: 400000
    train: {num_envs: 8, eval_every: 0, keep_best: false}
    env:
      track: random
      new_track_every: 3000
      tracks_at_once: 4
      pedal: true
      car: car1-stock1
      obs_keys: [angle, track, trackPos, speedX, speedY, speedZ]
    agent:
      expert: racingline
      rounds: 10
      round_steps: 40000
      regression: {hidden: [128, 128]}
    evidence: benchmarks/results/torcs_racer_seeds0-2.json
