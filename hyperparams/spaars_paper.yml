# SPAARS as the paper's Algorithm 1 states it (`python train.py --algo spaars_sac --env hopper-medium
# -conf hyperparams/spaars_paper.yml`), kept runnable next to spaars_sac.yml, the best version measured here:
# - the shared buffer B starts empty (Algorithm 1, step 2): no offline data in it, no critic pretraining;
# - pi_z is SAC in z-space with SAC's own target entropy -k (latent_target_entropy 'auto') and the paper's entropy
#   (latent_divergence 'entropy'); BC regresses pi_raw's mean onto the buffer's actions (bc_target 'buffer') and fits
#   no std (bc_fit_std false); one buffer sampled uniformly (offline_ratio null); K = 2 (clipped double Q).
# Not the paper's, because the code has no other way: pi_z is parametrised in the prior's coordinates (at most 2
# prior standard deviations from its mean, sb3_spaars.spaars.policies.LatentActor), and Phase 1 ends after
# max_phase1_steps when its exit test has not passed by then (the paper has no cap; every measured run needed it).
locomotion: &locomotion
  n_timesteps: !!float 3e5
  policy: 'MlpPolicy'
  learning_starts: 1000
  buffer_size: 1000000
  skill_model: null
  offline_data: false
  offline_ratio: null
  critic_pretrain_steps: 0
  variant: 'schedule'
  rnd_coef: 0.1
  plateau_tau: 0.01
  plateau_window: 20
  epsilon_bc: 0.05
  bc_target: 'buffer'
  bc_fit_std: false
  max_phase1_steps: 100000
  alpha_steps: 50000
  latent_divergence: 'entropy'
  latent_target_entropy: 'auto'
  policy_kwargs: "dict(n_critics=2)"

hopper-medium:
  <<: *locomotion
  skill_kwargs: {latent_dim: 2}
walker2d-medium:
  <<: *locomotion
  skill_kwargs: {latent_dim: 3}
halfcheetah-medium:
  <<: *locomotion
  skill_kwargs: {latent_dim: 3}
