"""SPAARS's update step against the phase table: who acts, what the TD target charges, how the gate holds, how a run resumes."""

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3.common.utils import set_random_seed

from sb3_spaars import SPAARS
from sb3_spaars.common.ensemble import sample_members
from sb3_spaars.skills import CVAE, OPAL
from sb3_spaars.spaars.phases import PHASE_TABLE, phase_role

LATENT_TEMPERATURE, RAW_TEMPERATURE = 0.3, 0.05  # distinct, so a charge names its actor


def hopper_model(variant="schedule", skill_model=None, n_critics=2, **kwargs):
    space = gym.make("hopper-medium").action_space
    th.manual_seed(0)
    skill_model = skill_model or CVAE(11, 3, 2, space.low, space.high, hidden=(16,))
    return SPAARS("MlpPolicy", "hopper-medium", skill_model=skill_model, variant=variant, learning_starts=50, seed=0,
                  latent_ent_coef=LATENT_TEMPERATURE, ent_coef=RAW_TEMPERATURE,
                  policy_kwargs={"net_arch": [16], "n_critics": n_critics}, **kwargs)


def observations(n=32, seed=0):
    return th.as_tensor(np.random.default_rng(seed).normal(size=(n, 11)), dtype=th.float32)


def enter(model, phase, alpha=0.4):
    if phase > 1:
        model.start_phase(phase, "test")
    if phase == 2 and model.variant == "schedule":
        model.set_alpha(alpha)


@pytest.mark.parametrize("variant, phase", sorted(PHASE_TABLE))
def test_the_executed_action_is_the_tables(variant, phase):
    model = hopper_model(variant, n_critics=3)
    enter(model, phase)
    policy, obs = model.policy, observations()
    with th.no_grad():
        out = policy.behaviour_action(obs, deterministic=True)
        _, _, a_z = policy.latent_action(obs, deterministic=True)
        a_raw = policy.actor(obs, deterministic=True)
    acts = phase_role(variant, phase).acts
    expected = {"latent": a_z, "raw": a_raw, "blend": 0.6 * a_z + 0.4 * a_raw}.get(acts)
    if acts == "gate":
        expected = th.where(out.gate.unsqueeze(-1), a_raw, a_z)
    th.testing.assert_close(out.action, expected)


@pytest.mark.parametrize("variant, phase", sorted(PHASE_TABLE))
def test_td_target_charges_the_density_the_table_names(variant, phase):
    model = hopper_model(variant, n_critics=5)
    enter(model, phase)
    policy, next_obs = model.policy, observations(64, seed=1)
    rewards, not_done = th.linspace(-1, 1, 64), (th.arange(64) % 7 != 0).float()
    th.manual_seed(11)
    target = model.critic_target_values(rewards, not_done, 0.99, next_obs)

    # The same draws again, each term computed here by hand, the target Q evaluated afresh for the action taken.
    th.manual_seed(11)
    with th.no_grad():
        nxt = policy.behaviour_action(next_obs, critic=model.critic_target, with_latent=False)
        members = sample_members(5)
        q_next = model.critic_target(next_obs, nxt.action, members).min(0).values
    charges = phase_role(variant, phase).target_charges
    if charges == "latent":
        charge = LATENT_TEMPERATURE * nxt.log_prob_z
    elif charges == "raw":
        charge = RAW_TEMPERATURE * nxt.log_prob_raw
    else:
        charge = th.where(nxt.uses_raw, RAW_TEMPERATURE * nxt.log_prob_raw, LATENT_TEMPERATURE * nxt.log_prob_z)
    th.testing.assert_close(target, rewards + not_done * 0.99 * (q_next - charge), rtol=1e-5, atol=1e-5)
    if phase == 1:
        assert nxt.log_prob_raw is None  # pi_raw does not act: its density cannot be charged
    if phase == 3:
        assert nxt.log_prob_z is None  # pi_z does not act: the target does not even sample it
    if charges == "raw" and phase == 2:
        # A blended action is charged pi_raw's density, not pi_z's: the two differ here by their temperatures alone.
        other = rewards + not_done * 0.99 * (q_next - LATENT_TEMPERATURE * nxt.log_prob_z)
        assert not th.allclose(target, other)


def test_gate_q_values_it_reuses_equal_a_fresh_evaluation():
    model = hopper_model("gate", n_critics=5)
    enter(model, 2)
    obs = observations(64, seed=2)
    with th.no_grad():
        out = model.policy.behaviour_action(obs, critic=model.critic_target)
        fresh = model.critic_target(obs, out.action)
    assert out.q_values is not None and out.q_values.shape == (5, 64)
    th.testing.assert_close(out.q_values, fresh)


def test_the_gate_holds_a_firing_choice_for_the_window_and_decides_first_at_the_next_window():
    """The gate is driven by its margin between steps: -inf fires everywhere, +inf nowhere."""
    space = gym.make("hopper-medium").action_space
    opal = OPAL(11, 3, 2, space.low, space.high, horizon=3, hidden=(16,), gru_hidden=8, gru_layers=1)
    model = hopper_model("gate", skill_model=opal, n_critics=3, warmup_steps=10**6, gate_sigma_max=float("inf"))
    policy, obs = model.policy, observations(4)
    a_raw = policy.actor(obs, deterministic=True).detach()

    def step():
        with th.no_grad():
            out = policy.act(obs, deterministic=True)
        a_z = policy.to_unit_scale(opal.decode(policy._held["rollout"]["z"], obs))
        return out, policy._held["rollout"]["raw"].clone(), a_z

    step()  # the lockout (Phase 1) opens a window: 2 steps of it are left when the gate takes over
    model.start_phase(2, "test")
    policy.gate_margin = -float("inf")
    for _ in range(2):  # the rest of that window: pi_z's choice holds, though the gate would fire now
        out, held, a_z = step()
        assert not held.any() and th.equal(out.gate, held)  # what the window executes is what the gate reports
        th.testing.assert_close(out.action, a_z)
    out, held, _ = step()  # the first window after the switch: the gate decides, and picks pi_raw
    assert held.all()
    th.testing.assert_close(out.action, a_raw)
    policy.gate_margin = float("inf")
    for _ in range(2):  # pi_raw holds to the window's end, though the gate now refuses everywhere
        out, held, _ = step()
        assert held.all() and th.equal(out.gate, held)
        th.testing.assert_close(out.action, a_raw)
    out, held, a_z = step()  # the next window: the refusal takes effect
    assert not held.any()
    th.testing.assert_close(out.action, a_z)


def run_state(model):
    return {
        "params": {k: v.clone() for k, v in model.policy.state_dict().items()},
        "phase_log": list(model.phase_log),
        "alpha": model.alpha,
        "temperatures": (float(model.log_ent_coef.exp()), float(model.log_latent_ent_coef.exp())),
        "detector": (model.plateau_detector.ema, list(model.plateau_detector.history)),
        "gate_tally": model.gate_tally.tolist(),
        "n_updates": model._n_updates,
        "bc_loss_ema": model.bc_loss_ema,
    }


def assert_same_run(a, b):
    assert a.keys() == b.keys()
    for name, tensor in a["params"].items():
        assert th.equal(tensor, b["params"][name]), name
    for key in a:
        if key != "params":
            assert a[key] == b[key], key


@pytest.mark.parametrize("variant, n_critics", [("schedule", 2), ("gate", 5)])
def test_resuming_mid_phase_2_is_the_uninterrupted_run(tmp_path, variant, n_critics):
    """learn(500) + save + load + learn(200) against learn(500) + learn(200) in one process, each with the env reset
    and the RNGs seeded at step 500 (what a loaded model cannot avoid: SB3 resets the env it is given)."""
    settings = dict(max_phase1_steps=300, alpha_steps=1000, warmup_steps=300, plateau_window=1)

    def first_part():
        model = hopper_model(variant, n_critics=n_critics, **settings)
        model.learn(500)
        assert model.phase == 2
        assert model.plateau_detector.ema is not None if variant == "schedule" else model.gate_tally[1] == 200
        return model

    def second_part(model):
        model.env.seed(7)
        set_random_seed(5)
        model.learn(200, reset_num_timesteps=False)
        return run_state(model)

    reference = first_part()
    reference._last_obs = None  # reset at step 500, as the loaded model's env is
    expected = second_part(reference)

    saved = first_part()
    saved.save(tmp_path / "spaars.zip")
    saved.save_replay_buffer(tmp_path / "buffer.pkl")
    loaded = SPAARS.load(tmp_path / "spaars.zip", env=gym.make("hopper-medium"), device="cpu")
    loaded.load_replay_buffer(tmp_path / "buffer.pkl")
    resumed = second_part(loaded)
    assert resumed["phase_log"][-1][0] == 300 and loaded.num_timesteps == 700
    assert_same_run(expected, resumed)


def test_a_second_learn_call_continues_the_episodes_rnd_sum():
    model = hopper_model(max_phase1_steps=10**6, plateau_window=2)
    model.learn(120)
    total, length, episodes = float(model.rnd_episode_sum[0]), float(model.rnd_episode_len[0]), model._episode_num
    assert length > 0  # an episode is under way at step 120
    model.learn(1, reset_num_timesteps=False)
    if model._episode_num == episodes:  # the same episode went on: its sum grew by one step's error, not restarted
        assert model.rnd_episode_len[0] == length + 1 and model.rnd_episode_sum[0] > total
    else:  # it ended at this step: the detector got its mean over every step, the two learn calls' together
        assert model.rnd_episode_len[0] == 0 and len(model.plateau_detector.history) == min(episodes + 1, 3)
    model.learn(1)  # reset_num_timesteps resets the envs: a new episode, a new sum
    assert model.rnd_episode_len[0] == 1
