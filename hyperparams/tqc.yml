# sb3-contrib TQC from scratch on the D4RL-named tasks: rl-zoo3's MuJoCo settings (hyperparams/tqc.yml, Hopper-v4;
# TQC's own defaults: 2 critics of 25 quantiles, the top 2 of each dropped from the target).
locomotion: &locomotion
  n_timesteps: !!float 1e6
  policy: 'MlpPolicy'
  learning_starts: 10000

hopper-medium: *locomotion
hopper-random: *locomotion
hopper-medium-replay: *locomotion
hopper-medium-expert: *locomotion
hopper-expert: *locomotion
walker2d-medium: *locomotion
walker2d-random: *locomotion
walker2d-medium-replay: *locomotion
walker2d-medium-expert: *locomotion
walker2d-expert: *locomotion
halfcheetah-medium: *locomotion
halfcheetah-random: *locomotion
halfcheetah-medium-replay: *locomotion
halfcheetah-medium-expert: *locomotion
halfcheetah-expert: *locomotion
