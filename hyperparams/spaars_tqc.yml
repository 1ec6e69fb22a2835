# SPAARSTQC (algo spaars_tqc): SPAARS with sb3-contrib TQC's critic, 2 members of 25 quantiles, the top 2 of each
# dropped from the soft target (TQC's defaults);
# every other knob as in spaars_unguarded.yml (named as in the paper in spaars_sac.yml).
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
  n_quantiles: 25
  top_quantiles_to_drop_per_net: 2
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
