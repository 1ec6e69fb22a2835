# sb3-contrib CrossQ from scratch on the D4RL-named tasks: rl-zoo3's MuJoCo settings (hyperparams/crossq.yml, Hopper-v4)
# but for the critic's width: sb3-contrib's default [1024, 1024] instead of rl-zoo3's [2048, 2048], as spaars_crossq.yml,
# which a 2-core CPU trains at a usable speed.
locomotion: &locomotion
  n_timesteps: !!float 1e6
  policy: 'MlpPolicy'
  learning_starts: 5000
  learning_rate: !!float 1e-3
  policy_delay: 3
  policy_kwargs: "dict(net_arch=dict(pi=[256, 256], qf=[1024, 1024]))"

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
