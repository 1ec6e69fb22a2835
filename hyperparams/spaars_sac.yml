# SPAARS on the D4RL-named locomotion tasks. Knobs are named as in the paper:
#   skill_kwargs.latent_dim = k, plateau_tau / plateau_window = Definition 1's tau / W, epsilon_bc = eps_BC,
#   alpha_steps = Phase 2's schedule length, policy_kwargs.n_critics = K, gate_margin = m,
#   gate_sigma_max = sigma_max, warmup_steps = T_warm, rnd_coef = the RND bonus weight.
# skill_model: null pretrains a CVAE on the task's dataset first (Phase 0); give a path to reuse one.
# offline_data: true seeds the replay buffer with the task's dataset and critic_pretrain_steps fits the critic
# on it before the first rollout: in benchmarks/results/offline_seed_*.json (hopper-medium, one seed, 15k
# steps) that kept the deterministic score at >= 19.5 for the first 10k steps, against a low of 7.8 without.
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

# SPAARS-SUPE's tasks: OPAL temporal skills (H = 10, k = 8, as OPAL) and the gate (m = 3, sigma_max = 10, K = 5)
# as in the paper's kitchen experiment. Not run in this repository yet: the datasets come from Minari
# (D4RL/kitchen/mixed-v2, D4RL/antmaze/*-v1), which needs a network this machine does not have, and pi_z starts at
# OPAL's prior rather than the paper's OPAL-IQL latent policy.
opal: &opal
  n_timesteps: !!float 3e5
  policy: 'MlpPolicy'
  learning_starts: 1000
  buffer_size: 2000000
  skill_model: null
  skill_kwargs: {kind: 'opal', latent_dim: 8, horizon: 10}
  offline_data: true
  critic_pretrain_steps: 5000
  variant: 'gate'
  rnd_coef: 0.1
  gate_margin: 3.0
  gate_sigma_max: 10.0
  warmup_steps: 10000
  policy_kwargs: "dict(n_critics=5)"

kitchen-mixed: *opal
antmaze-medium-play: *opal
antmaze-large-play: *opal
