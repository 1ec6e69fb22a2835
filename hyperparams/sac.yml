# SB3 SAC from scratch on the D4RL-named tasks: rl-zoo3's MuJoCo settings (hyperparams/sac.yml, Hopper-v4).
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
# maze2d (sparse reward, D4RL maps): the same settings, as a user trying SAC there would start.
maze2d-umaze: *locomotion
maze2d-medium: *locomotion
maze2d-large: *locomotion
