# IQL (Kostrikov et al., 2022) offline on the task's dataset, then online fine-tuning:
# `python train.py --algo iql --env hopper-medium`. IQL's locomotion settings: expectile 0.7, beta 3, AWR weights
# clipped at 100, rewards scaled by 1000 / the dataset's return range, 256x256 networks, lr 3e-4, batch 256.
# IQL trained 1M offline steps; 100k here (about 15-30 minutes on one CPU core of this project's machines).
locomotion: &locomotion
  n_timesteps: !!float 3e5
  policy: 'MlpPolicy'
  offline_data: true
  offline_steps: 100000
  expectile: 0.7
  beta: 3.0
  max_weight: 100.0
  reward_scale: 'normalize'
  learning_starts: 0
  batch_size: 256
  learning_rate: !!float 3e-4

hopper-medium: *locomotion
walker2d-medium: *locomotion
halfcheetah-medium: *locomotion
