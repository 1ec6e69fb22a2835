"""CVAE and OPAL on synthetic data with known structure; save/load; bad input."""

import warnings

import numpy as np
import pytest
import torch as th

from sb3_spaars.skills import CVAE, OPAL, ChunkData, PairData, SkillModel, SkillShapeError, chunk_starts, train_skill_model



def manifold_pairs(n=20_000, seed=0):
    """Actions in R^4 on a 2-dim manifold per state: a = 0.9 tanh(0.8 A u + 0.5 B s), u ~ U[-1, 1]^2."""
    rng = np.random.default_rng(seed)
    s = rng.uniform(-1, 1, (n, 3))
    u = rng.uniform(-1, 1, (n, 2))
    a_mat, b_mat = rng.normal(size=(2, 4)), rng.normal(size=(3, 4))
    return PairData(s, 0.9 * np.tanh(0.8 * u @ a_mat + 0.5 * s @ b_mat))


def small_cvae(latent_dim=3):
    return CVAE(3, 4, latent_dim, -np.ones(4), np.ones(4), hidden=(64, 64))


@pytest.fixture(scope="module")
def trained_cvae():
    model = small_cvae()
    report = train_skill_model(model, manifold_pairs(), steps=3000, batch_size=256, progress_bar=False)
    return model, report


def test_cvae_reconstructs_the_manifold_and_counts_its_dimensions(trained_cvae):
    model, report = trained_cvae
    # A decoder that ignores z can only output E[a | s]: its error is the spread of a given s (~0.5 here).
    assert report.epsilon_rec_prior > 0.4
    assert report.epsilon_rec < 0.1
    assert report.active_dims == 2  # the true manifold dimension, out of 3 latent dims
    assert not report.collapsed
    assert model.frozen
    assert model.train_report["active_dims"] == 2


def test_forced_collapse_is_reported():
    model = small_cvae()
    report = train_skill_model(model, manifold_pairs(5000), steps=600, batch_size=256, beta=100.0, beta_warmup_steps=0, progress_bar=False)
    assert report.collapsed and report.active_dims == 0
    assert report.epsilon_rec > 0.4


def test_decoded_actions_stay_in_bounds_and_gradients_reach_z(trained_cvae):
    model, _ = trained_cvae
    z = (th.randn(256, 3) * 50).requires_grad_(True)  # far outside the latent box
    actions = model.decode(z, th.rand(256, 3) * 2 - 1)
    assert actions.abs().max() <= 1.0
    actions.sum().backward()
    assert z.grad is not None and z.grad.abs().sum() > 0
    assert all(p.grad is None for p in model.parameters())  # frozen: no weight gradients
    assert model.latent_space.shape == (3,) and model.latent_space.high[0] == 2.0


def test_save_load_gives_identical_decodes(tmp_path, trained_cvae):
    model, _ = trained_cvae
    model.save(tmp_path / "cvae.pt")
    loaded = CVAE.load(tmp_path / "cvae.pt")
    z, s = th.randn(32, 3), th.rand(32, 3)
    assert th.equal(model.decode(z, s), loaded.decode(z, s))
    assert loaded.frozen and loaded.train_report["active_dims"] == 2
    assert isinstance(SkillModel.load(tmp_path / "cvae.pt"), CVAE)
    with pytest.raises(SkillShapeError, match="not a OPAL"):
        OPAL.load(tmp_path / "cvae.pt")
    with pytest.raises(SkillShapeError, match="No skill model at .*sb3_spaars.skills.pretrain"):  # names how to make one
        SkillModel.load(tmp_path / "opal4.pt")
    (tmp_path / "broken.pt").write_bytes(b"not a torch file")
    with pytest.raises(SkillShapeError, match="Cannot load a skill model"):
        SkillModel.load(tmp_path / "broken.pt")


def test_batchnorm_mu_fixes_the_spread_of_the_posterior_means():
    model = CVAE(3, 4, 3, -np.ones(4), np.ones(4), hidden=(64, 64), mu_batchnorm_gamma=0.5)
    data = manifold_pairs(2000)
    mean, _ = model.encode(*data.batch(np.arange(512)))
    np.testing.assert_allclose(mean.std(0, unbiased=False).detach().numpy(), 0.5, rtol=1e-2)
    np.testing.assert_allclose(mean.mean(0).detach().numpy(), 0.0, atol=1e-5)


def periodic_episodes(n_episodes=200, length=40, seed=0):
    """Sinusoidal actions whose amplitude the state does not show: only z can carry it."""
    rng = np.random.default_rng(seed)
    obs, act = [], []
    for _ in range(n_episodes):
        amp, freq, phase = rng.uniform(0.3, 0.9), rng.uniform(0.3, 0.8), rng.uniform(0, 2 * np.pi)
        angle = freq * np.arange(length) + phase
        obs.append(0.5 * np.stack([np.sin(angle), np.cos(angle)], 1))
        act.append(amp * np.stack([np.sin(angle + 1.0), np.cos(angle + 1.0)], 1))
    return np.concatenate(obs), np.concatenate(act), np.arange(1, n_episodes + 1) * length


def test_opal_reconstructs_periodic_chunks(tmp_path):
    obs, act, ends = periodic_episodes()
    data = ChunkData(obs, act, ends, horizon=4)
    model = OPAL(2, 2, 3, -np.ones(2), np.ones(2), horizon=4, hidden=(64, 64), gru_hidden=32, gru_layers=1)
    report = train_skill_model(model, data, steps=1500, batch_size=128, beta=0.1, progress_bar=False)
    assert report.epsilon_rec < 0.05
    assert report.epsilon_rec_prior > 3 * report.epsilon_rec
    model.save(tmp_path / "opal.pt")
    loaded = SkillModel.load(tmp_path / "opal.pt")
    assert isinstance(loaded, OPAL) and loaded.horizon == 4
    z, s = th.randn(8, 3), th.rand(8, 4, 2)
    assert th.equal(model.decode(z, s), loaded.decode(z, s))


def test_chunks_never_cross_an_episode_end():
    ends = np.array([5, 7, 15])  # episodes of 5, 2 and 8 steps
    starts = chunk_starts(ends, horizon=3)
    np.testing.assert_array_equal(starts, [0, 1, 2, 7, 8, 9, 10, 11, 12])
    episode_of_row = np.repeat(np.arange(3), np.diff(np.concatenate([[0], ends])))
    obs = np.stack([episode_of_row, np.arange(15)], 1).astype(np.float32)
    data = ChunkData(obs, np.zeros((15, 1)), ends, horizon=3)
    chunk_obs, _ = data.batch(np.arange(len(data)))
    assert chunk_obs.shape == (9, 3, 2)
    assert (chunk_obs[:, :, 0] == chunk_obs[:, :1, 0]).all()  # one episode per chunk
    assert (th.diff(chunk_obs[:, :, 1], dim=1) == 1).all()  # consecutive steps


def test_latent_dim_must_be_smaller_than_what_it_encodes():
    with pytest.raises(SkillShapeError, match="latent_dim 4 >= action_dim 4"):
        CVAE(3, 4, 4, -np.ones(4), np.ones(4))
    assert CVAE(3, 4, 4, -np.ones(4), np.ones(4), allow_large_latent=True).latent_dim == 4
    with pytest.raises(SkillShapeError, match="latent_dim 9 >= horizon \\* action_dim 8"):
        OPAL(3, 2, 9, -np.ones(2), np.ones(2), horizon=4)


def test_too_little_data_names_the_numbers():
    with pytest.raises(SkillShapeError, match="gives 100 pairs, 95 after holding out 5: fewer than the batch size 256"):
        train_skill_model(small_cvae(), manifold_pairs(100), steps=1, batch_size=256, progress_bar=False)
    obs, act, ends = periodic_episodes(n_episodes=3, length=6)
    opal = OPAL(2, 2, 2, -np.ones(2), np.ones(2), horizon=5, hidden=(8,), gru_hidden=4, gru_layers=1)
    with pytest.raises(SkillShapeError, match=r"gives 6 chunks \(horizon 5\)"):
        train_skill_model(opal, ChunkData(obs, act, ends, horizon=5), steps=1, batch_size=64, progress_bar=False)


def test_skill_model_checks_env_shapes():
    import gymnasium as gym

    model = CVAE(11, 3, 2, -np.ones(3), np.ones(3), hidden=(8,))
    model.check_spaces(gym.make("hopper-medium").observation_space, gym.make("hopper-medium").action_space)
    env = gym.make("walker2d-medium")
    with pytest.raises(SkillShapeError, match=r"observations \(11,\) and actions \(3,\).*observations \(17,\) and actions \(6,\)"):
        model.check_spaces(env.observation_space, env.action_space)


def test_prior_anchor_pulls_a_drifted_prior_back_into_the_latent_box():
    """The learned prior only fixes coordinates (the ELBO does not see a per-state shift of z): a prior started far
    off comes only part of the way back by itself; anchored, it returns to the origin at the same fit."""
    from sb3_spaars.skills.train import prior_anchor

    assert float(prior_anchor(th.ones(5, 2), th.zeros(5, 2))) == pytest.approx(1.0)  # 0.5 nats per unit-shifted dim
    reports, offsets = {}, {}
    for anchored in (False, True):
        th.manual_seed(0)
        model = small_cvae(latent_dim=2)
        with th.no_grad():
            model.prior_net[-1].bias[:2] += 5.0  # the prior's mean starts 5 away from the origin in every state
        reports[anchored] = train_skill_model(model, manifold_pairs(5000), steps=800, batch_size=256, anchor_prior=anchored,
                                              progress_bar=False)
        obs = th.as_tensor(np.random.default_rng(1).uniform(-1, 1, (512, 3)), dtype=th.float32)
        offsets[anchored] = float(model.prior(obs)[0].abs().mean())
    print(offsets, {k: (r.outside_initial_bound, r.latent_bound, r.epsilon_rec) for k, r in reports.items()})
    assert offsets[True] < 0.5 * offsets[False] and offsets[True] < 1.0
    assert reports[True].outside_initial_bound < 0.5 * reports[False].outside_initial_bound
    assert reports[True].epsilon_rec < 1.2 * reports[False].epsilon_rec + 0.02  # the coordinates cost no fit


def test_the_latent_box_widens_only_where_the_fitted_latents_leave_it(tmp_path):
    from sb3_spaars.skills.train import widened_latent_bound

    rng = np.random.default_rng(0)
    share = 1 - 0.9545**3  # N(0, I_3)'s share outside [-2, 2]^3
    standard, wide = (np.abs(rng.normal(0, scale, (20_000, 3))).max(-1) for scale in (1.0, 3.0))
    assert widened_latent_bound(standard, 2.0, share) == 2.0  # a standard normal's latents keep the box
    bound = widened_latent_bound(wide, 2.0, share)
    assert bound == pytest.approx(6.0, rel=0.05) and np.mean(wide > bound) == pytest.approx(share, abs=0.01)
    # A fit whose prior starts far off and is left unanchored: its latents leave [-2, 2]^k, the box follows them,
    # and the saved model, the warning and the latent action space all read the fitted box.
    th.manual_seed(0)
    model = small_cvae(latent_dim=2)
    with th.no_grad():
        model.prior_net[-1].bias[:2] += 5.0
    report = train_skill_model(model, manifold_pairs(5000), steps=400, batch_size=256, anchor_prior=False, progress_bar=False)
    assert report.outside_initial_bound > 0.5 and report.latent_bound > 2.5
    assert report.outside_latent_bound == pytest.approx(model.tolerated_outside_share(), abs=0.02)  # k = 2: 8.9%
    model.save(tmp_path / "wide.pt")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # widened, it no longer warns on load
        loaded = SkillModel.load(tmp_path / "wide.pt")
    assert loaded.latent_bound == pytest.approx(report.latent_bound)
    assert loaded.latent_space.high[0] == pytest.approx(report.latent_bound)  # what LatentActionWrapper exposes
    kept = train_skill_model(small_cvae(latent_dim=2), manifold_pairs(5000), steps=50, batch_size=256, anchor_prior=False,
                             fit_latent_bound=False, progress_bar=False)
    assert kept.latent_bound == 2.0


def test_a_skill_model_whose_latents_leave_the_box_warns_when_frozen():
    model = small_cvae()
    assert model.tolerated_outside_share() == pytest.approx(1 - 0.9545**3, abs=1e-3)  # k = 3: 13% outside [-2, 2]^3
    shares = {}
    for outside in (0.4, 0.2):  # above, then within, twice a standard normal's share
        model.train_report = {"outside_latent_bound": outside}
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            model.freeze()
        shares[outside] = [str(w.message) for w in caught if issubclass(w.category, UserWarning)]
    assert len(shares[0.4]) == 1 and "40% of this CVAE's held-out latents lie outside its latent box" in shares[0.4][0]
    assert shares[0.2] == []


def test_latent_transitions_sum_each_windows_rewards_and_end_where_it_ends():
    from sb3_spaars.data import OfflineDataset
    from sb3_spaars.skills.relabel import latent_transitions

    rng = np.random.default_rng(0)
    n, gamma = 12, 0.9
    terminals, timeouts = np.zeros(n, dtype=bool), np.zeros(n, dtype=bool)
    terminals[6], timeouts[11] = True, True  # an episode of 7 steps that falls, one of 5 cut by the time limit
    obs = rng.normal(size=(n, 3))
    data = OfflineDataset(obs, rng.uniform(-1, 1, (n, 2)), np.arange(n, dtype=np.float32), rng.normal(size=(n, 3)),
                          terminals, timeouts)
    th.manual_seed(0)
    opal = OPAL(3, 2, 1, -np.ones(2), np.ones(2), horizon=3, hidden=(8,), gru_hidden=8, gru_layers=1).freeze()
    latent = latent_transitions(data, opal, gamma)
    starts = np.array([0, 1, 2, 3, 4, 7, 8, 9])  # no window crosses the episode end at 7
    assert latent.n_transitions == 8
    np.testing.assert_allclose(latent["rewards"], starts + gamma * (starts + 1) + gamma**2 * (starts + 2), rtol=1e-6)
    np.testing.assert_array_equal(latent["observations"], data["observations"][starts])
    np.testing.assert_array_equal(latent["next_observations"], data["next_observations"][starts + 2])
    assert latent["terminals"].tolist() == [False] * 4 + [True] + [False] * 3  # only the window that ends in the fall
    assert latent["timeouts"].tolist() == [False] * 7 + [True]
    window = th.as_tensor(data["observations"][None, 7:10], dtype=th.float32), th.as_tensor(data["actions"][None, 7:10], dtype=th.float32)
    np.testing.assert_allclose(latent["actions"][5], opal.encode(*window)[0][0].clamp(-2, 2).numpy(), rtol=1e-5, atol=1e-6)
