# SB3 SAC on LatentActionWrapper: Phase 1 forever (the PLAS-style latent-only baseline), with `python train.py --algo sac
# --env hopper-medium -conf hyperparams/latent_sac.yml`. The wrapper loads the frozen CVAE that
# `python -m sb3_spaars.skills.pretrain <task> --model cvae` writes to logs/skills/<task>_cvae.pt.
# No uniform warm-up: random latents decode to on-manifold actions anyway, so learning starts as SPAARS's does.
hopper-medium:
  n_timesteps: !!float 3e5
  policy: 'MlpPolicy'
  learning_starts: 1000
  env_wrapper:
    - sb3_spaars.wrappers.LatentActionWrapper:
        skill_model: logs/skills/hopper-medium_cvae.pt
walker2d-medium:
  n_timesteps: !!float 3e5
  policy: 'MlpPolicy'
  learning_starts: 1000
  env_wrapper:
    - sb3_spaars.wrappers.LatentActionWrapper:
        skill_model: logs/skills/walker2d-medium_cvae.pt
