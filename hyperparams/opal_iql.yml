# OPAL-IQL fine-tuned (issue 20's `iql` row on the maze2d tasks; `python train.py --algo opal_iql --env maze2d-medium`,
# harness row `opal_iql`): `sb3_spaars.supe.OPALIQL`, IQL over the frozen OPAL that SUPE and SPAARS-SUPE use
# (H = 4, `logs/skills/<task>_opal4.pt`, spaars_sac.yml's maze2d comment makes it), offline on the dataset relabelled
# into 4-step latent windows (rewards summed with the wrapper's gamma 0.99), then online on the same latent MDP: what
# `python -m sb3_spaars.supe.opal_iql` trains offline, and SPAARS-SUPE's pi_z inherits. gamma = 0.99 ** 4 (one
# bootstrap per window; OPALIQL refuses another), maze2d's 0/1 rewards unscaled (as opal_iql), the
# buffer with room for the large maze's 3.9M windows and the online windows. n_timesteps counts skill windows.
maze2d: &maze2d
  n_timesteps: !!float 7.5e4
  policy: 'MlpPolicy'
  offline_data: true
  offline_steps: 100000
  expectile: 0.7
  beta: 3.0
  max_weight: 100.0
  reward_scale: 1.0
  gamma: 0.96059601
  buffer_size: 4500000
  learning_starts: 0
  batch_size: 256
  learning_rate: !!float 3e-4

maze2d-umaze:
  <<: *maze2d
  env_wrapper:
    - sb3_spaars.wrappers.LatentActionWrapper:
        skill_model: logs/skills/maze2d-umaze_opal4.pt
        gamma: 0.99
maze2d-medium:
  <<: *maze2d
  env_wrapper:
    - sb3_spaars.wrappers.LatentActionWrapper:
        skill_model: logs/skills/maze2d-medium_opal4.pt
        gamma: 0.99
maze2d-large:
  <<: *maze2d
  env_wrapper:
    - sb3_spaars.wrappers.LatentActionWrapper:
        skill_model: logs/skills/maze2d-large_opal4.pt
        gamma: 0.99
