# SPAARS's gate variant (`python train.py --algo spaars_sac --env hopper-medium -conf hyperparams/spaars_gate.yml`):
# spaars_gate_unguarded.yml (variant 'gate', K = 5, m = 3, sigma_max = 10: the paper's kitchen values) with the settings
# measured as the harness row spaars_gate+frozen_latent (benchmarks/RESULTS.md, issue 17). Not the paper's (each
# setting's docstring is in help(sb3_spaars.SPAARS)): the warm-up lockout is the gate's Phase 1 and runs the default
# schedule's KL trust region on mode episodes and its rollback (latent_divergence 'prior_kl', latent_kl_ramp 'returns',
# 2 standard errors, latent_kl_rollback); where the gate fires it executes the blend at the alpha the hand-over guard's
# windows accepted (handover_guard); and pi_z stays the policy the lockout accepted afterwards (gate_latent 'frozen',
# PEX's frozen offline policy), so its temperature stops climbing into the critic's target.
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
  latent_divergence: 'prior_kl'
  latent_kl_ramp: 'returns'
  latent_kl_tolerance: 2.0
  latent_kl_evidence: 'mode'
  latent_kl_rollback: true
  handover_guard: true
  gate_latent: 'frozen'

hopper-medium:
  <<: *locomotion
  skill_kwargs: {latent_dim: 2}
walker2d-medium:
  <<: *locomotion
  skill_kwargs: {latent_dim: 3}
halfcheetah-medium:
  <<: *locomotion
  skill_kwargs: {latent_dim: 3}

# SPAARS-SUPE (gate) on the maze2d tasks (`python train.py --algo spaars_sac --env maze2d-medium -conf
# hyperparams/spaars_gate.yml`): spaars_gate_unguarded.yml's maze2d entries (the paper's: the gate over the OPAL skills
# SUPE uses, H = 4, k = 8, one decision held per H-step window, pi_z inheriting OPAL-IQL's latent policy, K = 5, m = 3,
# sigma_max = 10, T_warm = 10k) with the settings measured as the harness row spaars_supe+guarded_early. Not the
# paper's (each setting's docstring is in help(sb3_spaars.SPAARS)): the lockout runs the KL trust region on mode
# episodes and its rollback, then pi_z stays frozen (PEX-style) and charges its density in training only; no RND and
# the dataset's own rewards (offline_reward 'dataset'); the gate's target takes the greedy pick, training's windows go
# to one ensemble member drawn at random (Thompson), and predict hands a window to pi_raw only where all K members rate
# it better (gate_rule 'unanimous'), behind the hand-over guard over predict alone, whose windows may pass early once
# their probes clear pi_z's reference by two standard errors. Measured at 100k (RESULTS.md, issue 20): maze2d-medium
# 186.1 (n=3, SUPE 182.0) with a dip of -3.0 against the paper's -51.1; maze2d-large 235.1 (n=2, SUPE 230.2), not
# tuned there.
maze2d: &maze2d
  n_timesteps: !!float 3e5
  policy: 'MlpPolicy'
  learning_starts: 1000
  buffer_size: 4500000  # maze2d-large's 4M rows and every online step beside them
  offline_data: true
  critic_pretrain_steps: 5000
  latent_init_steps: 5000
  offline_ratio: 0.5
  offline_reward: 'dataset'
  variant: 'gate'
  rnd_coef: 0.0
  gate_margin: 3.0
  gate_sigma_max: 10.0
  warmup_steps: 10000
  policy_kwargs: "dict(n_critics=5)"
  latent_divergence: 'prior_kl'
  latent_kl_ramp: 'returns'
  latent_kl_tolerance: 2.0
  latent_kl_evidence: 'mode'
  latent_kl_rollback: true
  gate_latent: 'frozen'
  latent_charge_training_only: true
  gate_target: 'greedy'
  gate_exploration: 'thompson'
  gate_rule: 'unanimous'
  handover_guard: true
  handover_guard_scope: 'predict'
  handover_early_pass: true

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
