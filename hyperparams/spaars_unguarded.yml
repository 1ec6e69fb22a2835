# SPAARS as the first benchmark table ran it (RESULTS.md's `spaars_unguarded` rows; spaars_sac.yml until the
# hand-over guard became its default): spaars_sac.yml's locomotion entries without the trust region, the rollbacks
# and the anchor, i.e. the paper's SAC in z-space (latent_divergence 'entropy') with the offline buffer, critic
# pretraining and pi_z's target entropy at the prior's (`python train.py --algo spaars_sac --env hopper-medium
# -conf hyperparams/spaars_unguarded.yml`). The harness's ablations (`spaars+<fix>`) are this entry with one fix on.
# Knobs are named as in the paper (see spaars_sac.yml).
locomotion: &locomotion
  n_timesteps: !!float 3e5
  policy: 'MlpPolicy'
  learning_starts: 1000
  buffer_size: 2000000
  skill_model: null
  offline_data: true
  critic_pretrain_steps: 5000
  variant: 'schedule'
  rnd_coef: 0.1
  plateau_tau: 0.01
  plateau_window: 20
  epsilon_bc: 0.05
  max_phase1_steps: 100000
  alpha_steps: 50000
  gate_margin: 3.0
  gate_sigma_max: 10.0
  warmup_steps: 10000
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
