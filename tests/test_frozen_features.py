"""The frozen-feature cache: each buffer row's p(z | s), p(z | s') and embedding, equal to what a batch computes."""

import math

import gymnasium as gym
import numpy as np
import pytest
import torch as th

from sb3_spaars import SPAARS
from sb3_spaars.skills import CVAE, OPAL
from sb3_spaars.spaars.frozen_features import FrozenFeatureCache, chunk_latents, chunk_rows


def skill(kind):
    space = gym.make("hopper-medium").action_space
    th.manual_seed(0)
    if kind == "opal":
        return OPAL(11, 3, 2, space.low, space.high, horizon=4, hidden=(16,), gru_hidden=8, gru_layers=1)
    return CVAE(11, 3, 2, space.low, space.high, hidden=(16,))


def hopper_spaars(kind="cvae", **kwargs):
    settings = {"learning_starts": 50, "seed": 0, "buffer_size": 300, "policy_kwargs": {"net_arch": [16]}, **kwargs}
    return SPAARS("MlpPolicy", "hopper-medium", skill_model=skill(kind), **settings)


@pytest.mark.parametrize("kind", ["cvae", "opal"])
def test_cached_rows_equal_what_a_batch_computes_after_the_buffer_wraps(kind):
    model = hopper_spaars(kind)
    model.learn(450)  # 300 rows: the last 150 overwrote rows the cache had filled
    buffer, policy = model.replay_buffer, model.policy
    assert buffer.full and model._frozen_features is not None
    rows = np.random.default_rng(1).integers(0, buffer.buffer_size, size=64)
    cached = model.frozen_features.lookup(buffer, rows)
    obs = th.as_tensor(buffer.observations[rows, 0]).float()
    next_obs = th.as_tensor(buffer.next_observations[rows, 0]).float()
    actions = th.as_tensor(buffer.actions[rows, 0])
    with th.no_grad():
        for got, want in zip(cached.prior, policy.skill_model.prior(obs), strict=True):
            assert th.equal(got, want)
        for got, want in zip(cached.next_prior, policy.skill_model.prior(next_obs), strict=True):
            assert th.equal(got, want)
        assert th.equal(cached.embedding, policy.skill_model.embed_step(obs, policy.to_env_scale(actions)))


def test_a_row_written_again_is_recomputed():
    model = hopper_spaars()
    model.learn(100)
    buffer, cache = model.replay_buffer, model.frozen_features
    row = np.array([3])
    before = cache.lookup(buffer, row).prior[0].clone()
    buffer.observations[3, 0] += 1.0  # an edit the cache is told of, as _store_transition tells it of each add
    assert th.equal(cache.lookup(buffer, row).prior[0], before)
    cache.forget(3)
    assert not th.equal(cache.lookup(buffer, row).prior[0], before)


@pytest.mark.parametrize("variant", ["schedule", "gate"])
def test_the_cache_trains_exactly_what_per_batch_features_train(variant):
    runs = {}
    for cached in (True, False):
        model = hopper_spaars(variant=variant, warmup_steps=150, frozen_feature_cache=cached)
        model.learn(400)  # the buffer wraps at 300; the gate leaves its lockout at 150
        assert (model._frozen_features is not None) == cached
        runs[cached] = model.policy.state_dict()
    assert runs[True].keys() == runs[False].keys()
    for key, tensor in runs[True].items():
        assert th.equal(tensor, runs[False][key]), key


def test_buffers_whose_batches_are_not_their_rows_are_computed_per_batch():
    one_env = hopper_spaars(optimize_memory_usage=True, replay_buffer_kwargs={"handle_timeout_termination": False})
    one_env.learn(60)
    assert not FrozenFeatureCache.supports(one_env.replay_buffer, None)
    assert one_env.sample_batch(16)[2] is None
    plain = hopper_spaars()
    plain.learn(60)
    assert plain.sample_batch(16)[2] is not None


def test_chunk_latents_encode_the_next_h_rows_cut_at_episode_ends_the_write_head_and_the_offline_rows_end():
    """A buffer of 8 written rows out of 12, an episode ending at row 4: each row's latent is the posterior mean of the
    chunk it starts, up to H = 4 rows, cut where its episode ends, at the first unwritten row, and at the first online
    row; a full buffer's chunks wrap around its end but stop at the oldest row."""
    model = hopper_spaars("opal", buffer_size=12, learning_starts=0)
    model.learn(8)  # 8 real transitions; a chunk that crossed the written rows would read zeros
    buffer, policy = model.replay_buffer, model.policy
    opal = policy.skill_model
    buffer.dones[:, 0] = 0.0
    buffer.dones[4, 0] = 1.0

    def encoded(steps):
        obs = th.as_tensor(buffer.observations[steps, 0]).float().unsqueeze(0)
        actions = policy.to_env_scale(th.as_tensor(buffer.actions[steps, 0]).unsqueeze(0))
        with th.no_grad():
            return opal.encode(obs, actions)[0][0]

    rows = np.array([0, 2, 4, 5, 6, 7])
    expected = [[0, 1, 2, 3], [2, 3, 4], [4], [5, 6, 7], [6, 7], [7]]
    got = chunk_latents(opal, buffer, chunk_rows(buffer, rows, 4), policy.to_env_scale)
    for row, steps in enumerate(expected):
        th.testing.assert_close(got[row], encoded(steps))
    got = chunk_latents(opal, buffer, chunk_rows(buffer, np.array([5, 0]), 4, sources=(2, 6)), policy.to_env_scale)
    th.testing.assert_close(got[0], encoded([5]))  # the one-step chunk: the step's own embedding
    th.testing.assert_close(got[1], encoded([0, 1]))  # online rows before the offline rows begin at 2
    th.testing.assert_close(got[0], opal.embed_step(th.as_tensor(buffer.observations[[5], 0]).float(),
                                                    policy.to_env_scale(th.as_tensor(buffer.actions[[5], 0])))[0])
    buffer.pos, buffer.full = 1, True  # row 0 is the newest, row 1 the oldest: a chunk from row 10 wraps to 0, then stops
    th.testing.assert_close(chunk_latents(opal, buffer, chunk_rows(buffer, np.array([10]), 4), policy.to_env_scale)[0], encoded([10, 11, 0]))
    cvae = hopper_spaars("cvae", buffer_size=12, learning_starts=0)
    cvae.learn(8)
    with th.no_grad():
        obs, actions = th.as_tensor(cvae.replay_buffer.observations[rows, 0]).float(), th.as_tensor(cvae.replay_buffer.actions[rows, 0])
        want = cvae.policy.action_embedding(obs, actions)
    th.testing.assert_close(chunk_latents(cvae.policy.skill_model, cvae.replay_buffer, chunk_rows(cvae.replay_buffer, rows, 1), cvae.policy.to_env_scale), want)
    awr = hopper_spaars("opal", latent_actor_loss="awr")  # a real learn through the chunks' path
    before = [p.clone() for p in awr.policy.latent_actor.parameters()]
    awr.learn(200)
    assert any(not th.equal(a, b) for a, b in zip(before, awr.policy.latent_actor.parameters(), strict=True))


def test_window_advantage_charges_the_soft_targets_density_at_each_state_after_the_first():
    """A_H = sum_{i<L} g^i r_i - sum_{1<=i<L} g^i c_i + g^L (1 - d) (Q_end - c_L) - V: columns past a chunk's length
    are ignored, and a one-step chunk is the soft TD target minus V."""
    from sb3_spaars.spaars.equations import window_advantage

    g = 0.9
    rewards = th.tensor([[1.0, 2.0, 3.0, 4.0], [1.0, 2.0, 99.0, 99.0], [5.0, 99.0, 99.0, 99.0]])
    charges = th.tensor([[0.5, 0.25, 0.125, 1.0], [0.5, 2.0, 99.0, 99.0], [0.75, 99.0, 99.0, 99.0]])
    lengths, v, q_end = th.tensor([4, 2, 1]), th.tensor([10.0, 20.0, 30.0]), th.tensor([6.0, 7.0, 8.0])
    got = window_advantage(rewards, charges, lengths, g, v, q_end, th.tensor([1.0, 0.0, 1.0]))
    want = [1 + 2 * g + 3 * g**2 + 4 * g**3 - (0.5 * g + 0.25 * g**2 + 0.125 * g**3) + g**4 * (6.0 - 1.0) - 10.0,
            1 + 2 * g - 0.5 * g - 20.0,  # ends in a terminal: neither the bootstrap nor its charge
            5 + g * (8.0 - 0.75) - 30.0]  # fmt: skip
    th.testing.assert_close(got, th.tensor(want))


def test_window_advantage_sums_the_chunks_rewards_and_bootstraps_after_it_unless_it_ended_in_a_terminal(tmp_path):
    """latent_awr_advantage="window": under a critic worth c + w s[0] and no charge, the advantage of the chunk a row
    starts is its discounted reward sum plus gamma^L V after it (none where the chunk ends in a terminal, a timeout
    bootstraps) minus V at its start, over the chunk rows :func:`chunk_rows` names; the rewards are the critic's own,
    the RND bonus added in Phase 1; the setting needs AWR and survives a save."""
    from tests.test_spaars import linear_ensemble

    model = hopper_spaars("opal", buffer_size=12, learning_starts=0, latent_actor_loss="awr",
                          latent_awr_advantage="window", rnd_coef=0.0)  # fmt: skip
    model.learn(8)
    buffer, c, w, g = model.replay_buffer, 7.0, 3.0, model.gamma
    critic = model.policy.critic = model.critic = linear_ensemble([0.0, 0.0], [c, c])
    with th.no_grad():
        critic.weights[0][:, 0, 0] = w  # V(s) = c + w s[0]: which state the bootstrap reads shows
        model.log_latent_ent_coef.fill_(-math.inf)  # temperature 0: no charge here (window_advantage's test has them)

    def v(obs_rows, next_obs=True):
        return c + w * float((buffer.next_observations if next_obs else buffer.observations)[obs_rows, 0, 0])

    buffer.dones[:, 0], buffer.timeouts[:, 0] = 0.0, 0.0
    buffer.dones[4, 0] = 1.0
    buffer.rewards[:8, 0] = np.arange(1.0, 9.0)  # row i earns i + 1
    rows = np.array([0, 2, 5])
    index, lengths = chunk_rows(buffer, rows, 4)
    assert lengths.tolist() == [4, 3, 3] and index[1, :3].tolist() == [2, 3, 4]
    v_start = th.tensor([v(r, next_obs=False) for r in rows])
    want = th.tensor([1 + 2 * g + 3 * g**2 + 4 * g**3 + g**4 * v(3), 3 + 4 * g + 5 * g**2, 6 + 7 * g + 8 * g**2 + g**3 * v(7)])
    close = {"rtol": 1e-5, "atol": 1e-4}
    th.testing.assert_close(model.chunk_advantage(chunk_rows(buffer, rows, 4), v_start), want - v_start, **close)
    buffer.timeouts[4, 0] = 1.0  # the episode was cut, not ended: the chunk from row 2 bootstraps from its last s'
    th.testing.assert_close(model.chunk_advantage(chunk_rows(buffer, rows[1:2], 4), v_start[1:2])[0], want[1] + g**3 * v(4) - v_start[1], **close)
    cut = 1 + 2 * g + g**2 * v(1) - v_start[0]  # the offline rows begin at row 2
    th.testing.assert_close(model.chunk_advantage(chunk_rows(buffer, rows[:1], 4, (2, 6)), v_start[:1])[0], cut, **close)
    buffer.pos, buffer.full = 1, True  # a full buffer: the chunk from row 10 wraps to row 0 and stops at the oldest row
    buffer.rewards[10:, 0], buffer.rewards[0, 0] = (20.0, 30.0), 40.0
    wrapped = 20 + 30 * g + 40 * g**2 + g**3 * v(0) - v(10, next_obs=False)
    th.testing.assert_close(model.chunk_advantage(chunk_rows(buffer, np.array([10]), 4), th.tensor([v(10, next_obs=False)]))[0], th.tensor(wrapped), **close)
    buffer.pos, buffer.full = 8, False
    buffer.rewards[:8, 0] = np.arange(1.0, 9.0)

    model.rnd_coef = 0.5  # Phase 1's reward carries the RND bonus over (s, z)
    obs, actions = th.as_tensor(buffer.observations[:8, 0]).float(), th.as_tensor(buffer.actions[:8, 0])
    bonus = model.policy.rnd.bonus(model.policy.rnd_input(obs, actions))
    th.testing.assert_close(model.critic_rewards(np.arange(8)), th.arange(1.0, 9.0) + 0.5 * bonus)

    trained = {}
    for kind in ("step", "window"):  # a real learn through the windows' path, from the same seed
        model = hopper_spaars("opal", latent_actor_loss="awr", latent_awr_advantage=kind)
        model.learn(200)
        trained[kind] = [p.clone() for p in model.policy.latent_actor.parameters()]
    assert any(not th.equal(a, b) for a, b in zip(trained["step"], trained["window"], strict=True))
    model.save(tmp_path / "window.zip")
    assert SPAARS.load(tmp_path / "window.zip").latent_awr_advantage == "window"
    hopper_spaars("opal").save(tmp_path / "sac.zip")  # pi_z by SAC: no regression for the window to weigh
    with pytest.raises(ValueError, match="latent_awr_advantage weighs the regression of latent_actor_loss='awr'"):
        SPAARS.load(tmp_path / "sac.zip", latent_awr_advantage="window")
    with pytest.raises(ValueError, match="latent_awr_advantage weighs the regression of latent_actor_loss='awr'"):
        hopper_spaars(latent_awr_advantage="window")
    with pytest.raises(ValueError, match="Unknown latent_awr_advantage 'episode'"):
        hopper_spaars(latent_actor_loss="awr", latent_awr_advantage="episode")
