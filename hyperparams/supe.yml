# SUPE (Wilcox et al., 2024) on the maze2d tasks: `python train.py --algo supe --env maze2d-medium`. The high level is
# RLPD (half of each batch from the dataset's H-step windows, 10 LayerNorm critics, a random-pair min) choosing an OPAL
# skill every H = 4 env steps (SUPE's skill length), the offline windows relabelled with a reward model plus an RND
# bonus. The wrapper loads the frozen OPAL that
# `python -m sb3_spaars.skills.pretrain maze2d-medium --model opal --horizon 4 --latent-dim 8 --allow-large-latent -o logs/skills/maze2d-medium_opal4.pt`
# writes (k = 8 equals H x dim(A) = 8 here: SUPE's size, no compression, hence --allow-large-latent); its gamma sums
# each window's rewards with SUPE's step_gamma.
maze2d: &maze2d
  n_timesteps: !!float 1e5
  policy: 'MlpPolicy'
  offline_data: true
  offline_ratio: 0.5
  rnd_coef: 1.0
  step_gamma: 0.99
  learning_starts: 1000
  batch_size: 256
  gradient_steps: 1
  learning_rate: !!float 3e-4
  policy_kwargs: "dict(n_critics=10, layer_norm=True, net_arch=[256, 256])"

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
