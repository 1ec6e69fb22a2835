# RLPD (Ball et al., 2023) on the D4RL-named locomotion tasks: `python train.py --algo rlpd --env hopper-medium`.
# RLPD's settings: symmetric sampling (offline_ratio 0.5, the task's dataset), 10 LayerNorm critics with a random-pair min
# target, batch 256, target entropy -dim(A)/2, lr 3e-4. RLPD's UTD ratio is 20; here gradient_steps = 1 (UTD 1),
# because on this project's 2-core CPU machines UTD 20 costs 20x the critic compute (see benchmarks/RESULTS.md).
locomotion: &locomotion
  n_timesteps: !!float 3e5
  policy: 'MlpPolicy'
  offline_data: true
  offline_ratio: 0.5
  learning_starts: 5000
  batch_size: 256
  gradient_steps: 1
  learning_rate: !!float 3e-4
  policy_kwargs: "dict(n_critics=10, layer_norm=True, net_arch=[256, 256])"

hopper-medium: *locomotion
walker2d-medium: *locomotion
halfcheetah-medium: *locomotion
# maze2d: the same settings (RLPD published none for maze2d).
maze2d-umaze: *locomotion
maze2d-medium: *locomotion
maze2d-large: *locomotion
