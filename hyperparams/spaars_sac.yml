# SPAARS on the D4RL-named locomotion tasks. Knobs are named as in the paper:
#   skill_kwargs.latent_dim = k, plateau_tau / plateau_window = Definition 1's tau / W, epsilon_bc = eps_BC,
#   alpha_steps = Phase 2's schedule length, policy_kwargs.n_critics = K, gate_margin = m,
#   gate_sigma_max = sigma_max, warmup_steps = T_warm, rnd_coef = the RND bonus weight.
# skill_model: null pretrains a CVAE on the task's dataset first (Phase 0); give a path to reuse one.
# offline_data: true seeds the replay buffer with the task's dataset and critic_pretrain_steps fits the critic
# on it before the first rollout: in benchmarks/results/offline_seed_*.json (hopper-medium, one seed, 15k
# steps) that kept the deterministic score at >= 19.5 for the first 10k steps, against a low of 7.8 without.
# Not the paper's (each setting's docstring is in help(sb3_spaars.SPAARS); measured in benchmarks/RESULTS.md,
# issue 17): safe policy improvement in both halves, on the returns of episodes the policy plays by its mode.
# Phase 1: pi_z's KL to the CVAE prior is budgeted (latent_divergence 'prior_kl'), the budget grows while windows
# of mode episodes score no worse than the starting pi_z (latent_kl_ramp 'returns', 2 standard errors), and a window
# that fails restores the last accepted pi_z (latent_kl_rollback). Phase 2: alpha advances only as far as such
# windows accept the blend (handover_guard), each window tested against the last one accepted (handover_reference
# 'accepted': a ratchet), and pi_raw is pulled toward the blend last accepted (raw_anchor_target 'accepted', weight
# 0.4 as TD3+BC's). The paper's literal algorithm: spaars_paper.yml; the
# first table's entry without these: spaars_unguarded.yml.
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
  latent_divergence: 'prior_kl'
  latent_kl_ramp: 'returns'
  latent_kl_tolerance: 2.0
  latent_kl_evidence: 'mode'
  latent_kl_rollback: true
  handover_guard: true
  handover_reference: 'accepted'
  raw_anchor_coef: 0.4
  raw_anchor_target: 'accepted'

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
# (D4RL/kitchen/mixed-v2, D4RL/antmaze/*-v1), which needs a network this machine does not have. pi_z starts at
# OPAL's prior here; give latent_init (as the maze2d entries below do) for the paper's OPAL-IQL warm start.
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

# SPAARS-SUPE on the maze2d tasks (schedule variant; the gate is spaars_gate.yml's maze2d entries): the OPAL skills SUPE
# uses (H = 4, k = 8; supe.yml says how to fit them), and pi_z inheriting OPAL-IQL's latent policy (latent_init), made by
# `python -m sb3_spaars.supe.opal_iql maze2d-medium --skill-model logs/skills/maze2d-medium_opal4.pt --save logs/skills/maze2d-medium_opal4_iql.zip`.
# SUPE's offline relabelling, which the paper's SPAARS-SUPE shares (offline_reward 'optimistic': a reward model and
# an RND fitted on the online half of each batch label the dataset's half, SUPE's offline_ratio 0.5 and rnd_coef 1).
# The critic is pretrained on the dataset's own rewards (maze2d's data are labelled; no batch has online rows yet),
# so that pi_z's first SAC steps do not pull the inherited policy toward a cold critic; Phase 1's RND bonus
# adds to every row's reward, the optimistic label's own to the dataset rows.
# The paper's settings otherwise (none of the locomotion entries' safe-improvement settings: unmeasured here).
# Measured on maze2d-medium seed 0 (benchmarks/RESULTS.md, issue 20): 176.1 at 100k, still in Phase 1 (the exit
# test's BC loss stays at ~0.76 against epsilon_bc 0.05), after a dip to -5.0 at 10k.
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
  variant: 'schedule'
  rnd_coef: 0.1
  max_phase1_steps: 100000
  alpha_steps: 50000
  policy_kwargs: "dict(n_critics=2)"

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
