# The first results table's gate variant (`-conf hyperparams/spaars_gate_unguarded.yml`), kept for its rows and the
# gate's ablations: the same settings as spaars_unguarded.yml except variant 'gate' and a K = 5 critic ensemble (the
# gate needs an ensemble std; m = 3, sigma_max = 10 are the paper's kitchen values). The gate measured best is
# spaars_gate.yml.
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
  variant: 'gate'
  rnd_coef: 0.1
  plateau_tau: 0.01
  plateau_window: 20
  epsilon_bc: 0.05
  max_phase1_steps: 100000
  alpha_steps: 50000
  gate_margin: 3.0
  gate_sigma_max: 10.0
  warmup_steps: 10000
  policy_kwargs: "dict(n_critics=5)"

hopper-medium:
  <<: *locomotion
  skill_kwargs: {latent_dim: 2}
walker2d-medium:
  <<: *locomotion
  skill_kwargs: {latent_dim: 3}
halfcheetah-medium:
  <<: *locomotion
  skill_kwargs: {latent_dim: 3}

# SPAARS-SUPE (gate) on the maze2d tasks as the paper has it (harness row spaars_supe): the gate over the OPAL skills
# SUPE uses (H = 4, k = 8), deciding once per H-step window and holding its choice for the window, pi_z inheriting
# OPAL-IQL's latent policy (spaars_sac.yml's maze2d comment says how to make both files), K = 5, m = 3, sigma_max = 10,
# T_warm = 10k, SUPE's offline relabelling included (as spaars_sac.yml's maze2d entries). Measured (RESULTS.md, issue
# 20): it dips by ~50 (medium) and ~78 (large) in the lockout; the gate measured best is spaars_gate.yml's.
maze2d: &maze2d
  n_timesteps: !!float 3e5
  policy: 'MlpPolicy'
  learning_starts: 1000
  buffer_size: 4500000  # maze2d-large's 4M rows and every online step beside them
  offline_data: true
  critic_pretrain_steps: 5000
  latent_init_steps: 5000
  offline_ratio: 0.5
  offline_reward: 'optimistic'
  optimistic_rnd_coef: 1.0
  variant: 'gate'
  rnd_coef: 0.1
  gate_margin: 3.0
  gate_sigma_max: 10.0
  warmup_steps: 10000
  policy_kwargs: "dict(n_critics=5)"

maze2d-umaze:
  <<: *maze2d
  skill_model: logs/skills/maze2d-umaze_opal4.pt
  latent_init: logs/skills/maze2d-umaze_opal4_iql.zip
maze2d-medium:
  <<: *maze2d
  skill_model: logs/skills/maze2d-medium_opal4.pt
  latent_init: logs/skills/maze2d-medium_opal4_iql.zip
maze2d-large:
  <<: *maze2d
  skill_model: logs/skills/maze2d-large_opal4.pt
  latent_init: logs/skills/maze2d-large_opal4_iql.zip
