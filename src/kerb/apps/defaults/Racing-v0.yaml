# Tuned defaults of `kerb train --env kerb/Racing-v0` (see LaneKeeping-v0.yaml for the layout).
# Racing: no speed limit, the reward is progress per unit time (kerb.envs.rewards.RACING_WEIGHTS),
# leaving the road ends the episode. PPO over 4096 cars on procedural circuits, LaneKeeping's
# PPO default without the limit; checkpoints ranked by laps, then mean speed on the validation
# layout.
recommended: ppo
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
    # The racer from a teacher: DAgger from the speed-profile driver (kerb.agents.speed_profile:
    # it knows each circuit's map; the student reads only the SCR sensors), 8 rounds of 20,000
    # labelled steps over 8 cars on procedural circuits. Chosen by hand, not yet shown to race
    # (no evidence file).
    steps: 160000
    train: {num_envs: 8, eval_every: 0, keep_best: false}
    env:
      track: random
      new_track_every: 500
      pedal: true
    agent:
      expert: speedprofile
      rounds: 8
      round_steps: 20000
