# The search space of `kerb tune --algo A`, one entry per algorithm.
# Keys are the `key=value` overrides of `kerb train` (agent keys bare, env keys as `env.KEY`,
# loop keys by name); each value is one distribution:
#   {log_uniform: [LOW, HIGH]}   a float drawn on a log scale
#   {uniform: [LOW, HIGH]}       a float
#   {int: [LOW, HIGH]}           an integer, both ends included
#   {choice: [A, B, ...]}        one of the values (lists allowed: network widths)
# Every (algorithm, env) default in ../defaults/ must be a point of its algorithm's space, so
# that the search's first trial is the default it tries to beat (a test checks it).
ppo:
  lr: {log_uniform: [3.0e-4, 3.0e-3]}
  hidden: {choice: [[32, 32], [64, 64], [128, 128]]}
  activation: {choice: [relu, tanh]}
  epochs: {choice: [1, 2, 4]}
  minibatches: {choice: [4, 8, 16]}
  gamma: {choice: [0.99, 0.995, 0.998]}
  log_std_init: {choice: [-1.0, -0.5, 0.0]}
  env.initial_speed_kmh: {choice: [0.0, 50.0, 100.0]}
  env.new_track_every: {choice: [500, 1000, 2000]}
ddac:
  actor_lr: {log_uniform: [1.0e-4, 1.0e-3]}
  critic_lr: {log_uniform: [3.0e-4, 3.0e-3]}
  actor_hidden: {choice: [[64, 64], [128, 128], [256, 256]]}
  critic_hidden: {choice: [[64, 64], [128, 128], [256, 256]]}
  noise_sigma: {choice: [0.1, 0.2, 0.3]}
  gamma: {choice: [0.98, 0.99, 0.995]}
  batch_size: {choice: [128, 256, 512]}
  env.initial_speed_kmh: {choice: [0.0, 50.0, 100.0]}
dqn:
  lr: {log_uniform: [1.0e-4, 1.0e-3]}
  hidden: {choice: [[64, 64], [128, 128], [256, 256]]}
  gamma: {choice: [0.98, 0.99, 0.995]}
  epsilon_decay_steps: {choice: [50000, 100000, 200000]}
  batch_size: {choice: [128, 256, 512]}
  env.initial_speed_kmh: {choice: [0.0, 50.0, 100.0]}
