"""latent_critic="window": pi_z read by a critic over its own H-step decisions, Q_H(s, z), beside the shared Q(s, a)."""

import math

import gymnasium as gym
import numpy as np
import pytest
import torch as th

from sb3_spaars import SPAARS, SPAARSTQC
from sb3_spaars.common.ensemble import EnsembleCritic
from sb3_spaars.spaars.equations import window_return, window_td_target
from sb3_spaars.spaars.frozen_features import chunk_latents, chunk_rows
from tests.test_frozen_features import hopper_spaars, skill


def linear_window_critic(obs_weight=0.0, latent_weight=0.0, offsets=(0.0, 0.0), latent_dim=2):
    """Q_H,k(s, z) = obs_weight * s[0] + latent_weight * z[0] + offsets[k]: values known by hand."""
    critic = EnsembleCritic(11, latent_dim, len(offsets), net_arch=[])
    with th.no_grad():
        critic.weights[0].zero_()
        critic.weights[0][:, 0, 0] = obs_weight
        critic.weights[0][:, 11, 0] = latent_weight
        critic.biases[0][:, 0, 0] = th.tensor(offsets)
    return critic


def test_window_td_target_is_the_chunks_return_plus_one_discounted_soft_value_after_it():
    g = 0.9
    rewards = th.tensor([[1.0, 2.0, 3.0, 4.0], [5.0, 6.0, 99.0, 99.0]])  # the second chunk is 2 long: 99s ignored
    lengths = th.tensor([4, 2])
    returns = window_return(rewards, lengths, g)
    th.testing.assert_close(returns, th.tensor([1 + 2 * g + 3 * g**2 + 4 * g**3, 5 + 6 * g]))
    target = window_td_target(returns, lengths, g, th.tensor([1.0, 0.0]), th.tensor([10.0, 10.0]), th.tensor([2.0, 2.0]))
    th.testing.assert_close(target, th.tensor([returns[0] + g**4 * (10.0 - 2.0), returns[1]]))  # one charge, at s_{t+L}


def test_window_targets_sum_each_chunk_and_bootstrap_after_it_unless_it_ended_in_a_terminal():
    """On a real buffer: the target of the chunk a row starts is its discounted rewards plus gamma^L times the target
    members' minimum after it (none after a terminal, a timeout bootstraps), and its latent is the chunk's posterior
    mean; at a positive temperature the state after the chunk is charged pi_z's own log-ratio to the prior, once."""
    model = hopper_spaars("opal", buffer_size=12, learning_starts=0, latent_critic="window", rnd_coef=0.0,
                          latent_divergence="prior_kl", latent_target_kl=1.0)  # fmt: skip
    model.learn(8)
    buffer, c, w, g = model.replay_buffer, 7.0, 3.0, model.gamma
    # Reads s[0] (which state shows); the members differ by 2: the bootstrap is their minimum.
    model.policy.window_critic_target = linear_window_critic(obs_weight=w, offsets=(c, c + 2.0))
    with th.no_grad():
        model.log_latent_ent_coef.fill_(-math.inf)  # temperature 0 first: no charge

    def v(row):
        return c + w * float(buffer.next_observations[row, 0, 0])

    buffer.dones[:, 0], buffer.timeouts[:, 0] = 0.0, 0.0
    buffer.dones[4, 0] = 1.0
    buffer.rewards[:8, 0] = np.arange(1.0, 9.0)  # row i earns i + 1
    chunk = chunk_rows(buffer, np.array([0, 2, 5]), 4)
    z_chunk, target = model.window_targets(chunk)
    want = th.tensor([1 + 2 * g + 3 * g**2 + 4 * g**3 + g**4 * v(3), 3 + 4 * g + 5 * g**2, 6 + 7 * g + 8 * g**2 + g**3 * v(7)])
    th.testing.assert_close(target, want, rtol=1e-5, atol=1e-4)
    th.testing.assert_close(z_chunk, chunk_latents(model.policy.skill_model, buffer, chunk, model.policy.to_env_scale))
    buffer.timeouts[4, 0] = 1.0  # cut, not ended: the chunk from row 2 bootstraps from its last s'
    _, cut = model.window_targets(chunk_rows(buffer, np.array([2]), 4))
    th.testing.assert_close(cut[0], want[1] + g**3 * v(4), rtol=1e-5, atol=1e-4)
    with th.no_grad():
        model.log_latent_ent_coef.fill_(math.log(0.5))
    end_obs = th.as_tensor(buffer.next_observations[[3], 0]).float()
    th.manual_seed(5)
    _, charged = model.window_targets(chunk_rows(buffer, np.array([0]), 4))
    th.manual_seed(5)  # the same z' as the target drew: pi_z's log pi - log p there
    log_ratio = model.policy.latent_actor.sample(end_obs)[1]
    th.testing.assert_close(charged[0], want[0] - g**4 * 0.5 * log_ratio[0], rtol=1e-5, atol=1e-4)


def test_pi_z_climbs_the_window_critic_at_its_own_samples():
    """pi_z's SAC loss reads Q_H(s, z), not the shared critic at Dec(z, s): under Q_H = +-20 z[0] its mode's z[0]
    rises or falls with the sign, from the same start (the shared critic is the same in both)."""
    obs = th.as_tensor(np.random.default_rng(3).normal(size=(64, 11)), dtype=th.float32)
    modes = {}
    for sign in (1.0, -1.0):
        model = hopper_spaars("opal", latent_critic="window")
        policy = model.policy
        policy.window_critic = linear_window_critic(latent_weight=20.0 * sign)
        for step in range(101):
            if step in (0, 100):
                with th.no_grad():
                    modes[sign, step] = float(policy.latent_actor.sample(obs, deterministic=True)[0][:, 0].mean())
            z, log_prob_z, a_z = policy.latent_action(obs)
            loss = model.latent_loss(obs, th.zeros(64, 3), None, None, None, th.tensor(0.01), log_prob_z, z)
            policy.latent_actor.optimizer.zero_grad()
            loss.backward()
            policy.latent_actor.optimizer.step()
    assert modes[1.0, 0] == modes[-1.0, 0]
    assert modes[1.0, 100] > modes[1.0, 0] + 0.25 and modes[-1.0, 100] < modes[-1.0, 0] - 0.25


def test_the_window_critic_pretrains_with_the_shared_critic_and_pi_z_waits():
    """train(update_actors=False), the critic pretraining: Q_H takes its steps beside the shared critic, pi_z none."""
    model = hopper_spaars("opal", latent_critic="window", learning_starts=0)
    model.learn(60)
    policy = model.policy
    before = {name: [p.clone() for p in module.parameters()] for name, module in
              (("window", policy.window_critic), ("shared", policy.critic), ("pi_z", policy.latent_actor))}  # fmt: skip
    model.train(3, 32, update_actors=False)
    after = {"window": policy.window_critic, "shared": policy.critic, "pi_z": policy.latent_actor}
    changed = {name: any(not th.equal(a, b) for a, b in zip(before[name], module.parameters(), strict=True))
               for name, module in after.items()}  # fmt: skip
    assert changed == {"window": True, "shared": True, "pi_z": False}


@pytest.mark.parametrize("loss", ["sac", "awr"])
def test_the_window_critic_learns_follows_its_target_and_survives_a_save(tmp_path, loss):
    model = hopper_spaars("opal", latent_critic="window", latent_actor_loss=loss)
    policy = model.policy
    start = [p.clone() for p in policy.window_critic.parameters()]
    shared = hopper_spaars("opal", latent_actor_loss=loss)
    assert shared.policy.window_critic is None
    model.learn(150)
    assert all(not th.equal(a, b) for a, b in zip(start, policy.window_critic.parameters(), strict=True))
    moved = [not th.equal(a, b) for a, b in zip(start, policy.window_critic_target.parameters(), strict=True)]
    assert all(moved)  # Polyak steps toward the critic, not copies of it
    assert any(not th.equal(a, b) for a, b in zip(policy.window_critic.parameters(), policy.window_critic_target.parameters(), strict=True))
    assert "train/window_critic_loss" in model.logger.name_to_value
    model.save(tmp_path / "window.zip")
    loaded = SPAARS.load(tmp_path / "window.zip", env=gym.make("hopper-medium"))
    assert loaded.latent_critic == "window"
    for name, tensor in policy.window_critic.state_dict().items():
        assert th.equal(tensor, loaded.policy.window_critic.state_dict()[name]), name
    for name, tensor in policy.window_critic_target.state_dict().items():
        assert th.equal(tensor, loaded.policy.window_critic_target.state_dict()[name]), name
    saved_state = policy.window_critic.optimizer.state_dict()["state"]
    loaded_state = loaded.policy.window_critic.optimizer.state_dict()["state"]
    assert th.equal(saved_state[0]["exp_avg"], loaded_state[0]["exp_avg"])
    with pytest.raises(ValueError, match="was trained with latent_critic='window'; loading cannot change it to 'shared'"):
        SPAARS.load(tmp_path / "window.zip", latent_critic="shared")
    shared.save(tmp_path / "shared.zip")
    with pytest.raises(ValueError, match="was trained with latent_critic='shared'; loading cannot change it to 'window'"):
        SPAARS.load(tmp_path / "shared.zip", latent_critic="window")


def test_bad_window_critic_settings_name_the_fix():
    with pytest.raises(ValueError, match="latent_critic='window' already rates each H-step chunk"):
        hopper_spaars("opal", latent_critic="window", latent_actor_loss="awr", latent_awr_advantage="window")
    with pytest.raises(ValueError, match="Unknown latent_critic 'options'"):
        hopper_spaars("opal", latent_critic="options")
    with pytest.raises(ValueError, match="not built beside TQC's or CrossQ's critic"):
        SPAARSTQC("MlpPolicy", "hopper-medium", skill_model=skill("opal"), latent_critic="window", n_quantiles=5,
                  policy_kwargs={"net_arch": [16]})  # fmt: skip
    with pytest.raises(ValueError, match="set by latent_critic='window'"):
        hopper_spaars("opal", policy_kwargs={"net_arch": [16], "window_critic": True})
    model = hopper_spaars("opal", latent_critic="window", frozen_feature_cache=False)  # no rows: no chunks to read
    with pytest.raises(ValueError, match="latent_critic='window' reads each batch row's next H rows"):
        model.learn(60)
