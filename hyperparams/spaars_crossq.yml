# SPAARSCrossQ (algo spaars_crossq): SPAARS with sb3-contrib CrossQ's critic (batch renormalization, no target
# network), CrossQ's learning rate 1e-3, Adam betas (0.5, 0.999), policy_delay 3 and sb3-contrib's default widths
# (pi [256, 256], qf [1024, 1024]);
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
  learning_rate: !!float 1e-3
  policy_delay: 3
  policy_kwargs: "dict(n_critics=2, net_arch=dict(pi=[256, 256], qf=[1024, 1024]))"

hopper-medium:
  <<: *locomotion
  skill_kwargs: {latent_dim: 2}
walker2d-medium:
  <<: *locomotion
  skill_kwargs: {latent_dim: 3}
halfcheetah-medium:
  <<: *locomotion
  skill_kwargs: {latent_dim: 3}
