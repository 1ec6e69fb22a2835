"""The SPAARS algorithm: warm start, blend, gate, BC, ensemble, save/load/resume, bad input, a short learn()."""

import csv

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import configure
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_spaars import SPAARS
from sb3_spaars.skills import CVAE, SkillShapeError
from sb3_spaars.spaars import EnsembleCritic
from sb3_spaars.common.ensemble import sample_members
from sb3_spaars.spaars.equations import (
    anchor_weight,
    blend_action,
    ensemble_target,
    exploitation_advantage,
    gate_fires,
    latent_kl_budget,
    latent_kl_trust_region,
)



def hopper_cvae():
    space = gym.make("hopper-medium").action_space
    th.manual_seed(0)
    return CVAE(11, 3, 2, space.low, space.high, hidden=(16,))


def hopper_spaars(**kwargs):
    settings = {"learning_starts": 50, "seed": 0, **kwargs}
    settings["policy_kwargs"] = {"net_arch": [16], **kwargs.get("policy_kwargs", {})}
    return SPAARS("MlpPolicy", "hopper-medium", skill_model=settings.pop("skill_model", hopper_cvae()), **settings)


def observations(n=64, seed=0):
    return th.as_tensor(np.random.default_rng(seed).normal(size=(n, 11)), dtype=th.float32)


def test_latent_actor_starts_at_the_prior_mean():
    model = hopper_spaars()
    obs = observations()
    z, _, a_z = model.policy.latent_action(obs, deterministic=True)
    prior_mean, prior_log_std = model.policy.skill_model.prior(obs)
    th.testing.assert_close(z, prior_mean.clamp(-2, 2), atol=1e-5, rtol=1e-5)
    # Sampled z stay within `spread` prior standard deviations of the prior mean.
    samples = th.stack([model.policy.latent_action(obs)[0] for _ in range(50)])
    reach = (samples - prior_mean).abs() / prior_log_std.exp()
    assert reach.max() <= 2.0 + 1e-4 and reach.std() > 0.1
    th.testing.assert_close(a_z, model.policy.to_unit_scale(model.policy.skill_model.decode(z, obs)))


def test_executed_action_is_the_blend():
    model = hopper_spaars()
    model.start_phase(2, "test")
    model.set_alpha(0.3)
    obs = observations()
    out = model.policy.behaviour_action(obs, deterministic=True)
    _, _, a_z = model.policy.latent_action(obs, deterministic=True)
    a_raw = model.policy.actor(obs, deterministic=True)
    th.testing.assert_close(out.action, 0.7 * a_z + 0.3 * a_raw)
    th.testing.assert_close(out.action, blend_action(a_z, a_raw, 0.3))
    model.start_phase(3, "test")
    th.testing.assert_close(model.policy.behaviour_action(obs, deterministic=True).action, a_raw)
    predicted, _ = model.predict(obs.numpy(), deterministic=True)  # predict() follows the curriculum too
    np.testing.assert_allclose(predicted, model.policy.to_env_scale(a_raw).detach().numpy(), rtol=1e-5, atol=1e-6)


def test_gate_statistics_on_hand_built_values():
    q_raw = th.tensor([[10.0, 10.0, 10.0], [12.0, 30.0, 10.0]])  # (K=2, B=3)
    q_z = th.tensor([[5.0, 5.0, 9.0], [5.0, 5.0, 9.0]])
    advantage, sigma = exploitation_advantage(q_raw, q_z)
    th.testing.assert_close(advantage, th.tensor([6.0, 15.0, 1.0]))
    th.testing.assert_close(sigma, th.tensor([1.0, 10.0, 0.0]))
    # Fires only where both hold: advantage > 3 and sigma < 10.
    assert gate_fires(advantage, sigma, margin=3.0, sigma_max=10.0).tolist() == [True, False, False]
    assert gate_fires(advantage, sigma, margin=0.5, sigma_max=11.0).tolist() == [True, True, True]


def linear_ensemble(slopes, offsets, obs_dim=11, action_dim=3):
    """Q_k(s, a) = slope_k * a[0] + offset_k: a critic whose every value is known."""
    critic = EnsembleCritic(obs_dim, action_dim, len(slopes), net_arch=[])
    with th.no_grad():
        critic.weights[0].zero_()
        critic.weights[0][:, obs_dim, 0] = th.tensor(slopes)
        critic.biases[0][:, 0, 0] = th.tensor(offsets)
    return critic


@pytest.mark.parametrize(
    "slopes, offsets, margin, sigma_max",
    [([20.0, 20.0], [0.0, 0.0], 3.0, 10.0), ([20.0, 20.0], [0.0, 50.0], 3.0, 10.0), ([20.0, 20.0], [0.0, 0.0], 100.0, 10.0), ([-20.0, -20.0], [0.0, 0.0], 3.0, 10.0)],
)
def test_gate_fires_exactly_when_both_conditions_hold(slopes, offsets, margin, sigma_max):
    model = hopper_spaars(variant="gate", gate_margin=margin, gate_sigma_max=sigma_max)
    model.start_phase(2, "test")
    model.policy.critic = linear_ensemble(slopes, offsets)
    obs = observations(256)
    with th.no_grad():
        out = model.policy.behaviour_action(obs, deterministic=False)
    q_raw = np.array([s * out.a_raw[:, 0].numpy() + o for s, o in zip(slopes, offsets)])
    q_z = np.array([s * out.a_z[:, 0].numpy() + o for s, o in zip(slopes, offsets)])
    expected = (q_raw.mean(0) - q_z.mean(0) > margin) & (q_raw.std(0) < sigma_max)
    np.testing.assert_array_equal(out.gate.numpy(), expected)
    np.testing.assert_array_equal(out.action.numpy(), np.where(expected[:, None], out.a_raw.numpy(), out.a_z.numpy()))
    if offsets[1] == 50.0 or margin == 100.0:
        assert not expected.any()  # disagreement or margin blocks it everywhere
    elif slopes[0] > 0:
        assert expected.any() and not expected.all()  # the gate splits the states by which actor's action is larger


def test_ensemble_critic_matches_its_members_and_the_targets():
    critic = EnsembleCritic(4, 2, 5, net_arch=[8])
    obs, act = th.randn(7, 4), th.randn(7, 2)
    q = critic(obs, act)
    assert q.shape == (5, 7)
    x = th.cat([obs, act], -1)
    for k in range(5):
        manual = th.relu(x @ critic.weights[0][k] + critic.biases[0][k]) @ critic.weights[1][k] + critic.biases[1][k]
        th.testing.assert_close(q[k], manual.squeeze(-1))
    members = sample_members(5)
    assert len(set(members.tolist())) == 2
    th.testing.assert_close(critic(obs, act, members), q[members])  # only the pair is computed, same values
    th.testing.assert_close(ensemble_target(q[members]), q[members].min(0).values)
    assert sample_members(2) is None  # K = 2: both members, SAC's clipped double-Q


def test_bc_drives_the_raw_actor_onto_the_decoded_actions():
    model = hopper_spaars(max_phase1_steps=10**6, learning_starts=100)
    model.learn(1500)
    assert model.phase == 1
    data = model.replay_buffer.sample(512)
    gap_trained = ((model.policy.actor(data.observations.float(), deterministic=True) - data.actions) ** 2).sum(-1).mean()
    fresh = hopper_spaars()
    gap_fresh = ((fresh.policy.actor(data.observations.float(), deterministic=True) - data.actions) ** 2).sum(-1).mean()
    assert gap_trained < 0.3 * gap_fresh
    assert model.bc_loss_ema is not None and model.bc_loss_ema < 0.3 * float(gap_fresh)


def test_save_load_resume_keeps_everything(tmp_path):
    model = hopper_spaars(max_phase1_steps=300, alpha_steps=1000)
    model.learn(500)
    assert model.phase == 2 and model.alpha == pytest.approx(0.2)
    model.save(tmp_path / "spaars.zip")
    model.save_replay_buffer(tmp_path / "buffer.pkl")
    loaded = SPAARS.load(tmp_path / "spaars.zip", env=gym.make("hopper-medium"))
    loaded.load_replay_buffer(tmp_path / "buffer.pkl")
    assert (loaded.phase, loaded.alpha, loaded.phase_start) == (2, pytest.approx(0.2), 300)
    assert loaded.plateau_detector == model.plateau_detector
    assert loaded.replay_buffer.pos == model.replay_buffer.pos
    for name, tensor in model.policy.state_dict().items():  # skill model, both actors, ensemble, RND, alpha, phase
        assert th.equal(tensor, loaded.policy.state_dict()[name]), name
    for name in ("actor", "latent_actor", "critic", "rnd"):
        saved = getattr(model.policy, name).optimizer.state_dict()["state"]
        restored = getattr(loaded.policy, name).optimizer.state_dict()["state"]
        assert all(th.equal(saved[k]["exp_avg"], restored[k]["exp_avg"]) for k in saved), name
    obs = observations(8).numpy()
    np.testing.assert_allclose(model.predict(obs, deterministic=True)[0], loaded.predict(obs, deterministic=True)[0])
    loaded.learn(200, reset_num_timesteps=False)
    assert loaded.num_timesteps == 700 and loaded.alpha == pytest.approx(0.4)
    # Settings given to load() reach the parts that use them (SB3 alone would set unused attributes), and persist.
    tuned = SPAARS.load(tmp_path / "spaars.zip", plateau_tau=0.5, plateau_window=3, gate_margin=7.0)
    assert (tuned.plateau_detector.tau, tuned.plateau_detector.window, tuned.policy.gate_margin) == (0.5, 3, 7.0)
    tuned.save(tmp_path / "tuned.zip")
    assert SPAARS.load(tmp_path / "tuned.zip").policy.gate_margin == 7.0
    with pytest.raises(ValueError, match="'schedule'-variant SPAARS model; loading cannot make it 'gate'"):
        SPAARS.load(tmp_path / "spaars.zip", variant="gate")
    with pytest.raises(ValueError, match="raw_anchor_coef must be >= 0"):
        SPAARS.load(tmp_path / "spaars.zip", raw_anchor_coef=-0.1)


def test_bad_input_fails_at_construction():
    cvae = hopper_cvae()
    with pytest.raises(AssertionError, match="action space"):
        SPAARS("MlpPolicy", "CartPole-v1", skill_model=cvae)
    with pytest.raises(SkillShapeError, match=r"observations \(17,\) and actions \(6,\)"):
        SPAARS("MlpPolicy", "walker2d-medium", skill_model=cvae)
    with pytest.raises(ValueError, match="n_critics'\\] must be at least 1"):
        SPAARS("MlpPolicy", "hopper-medium", skill_model=cvae, policy_kwargs={"n_critics": 0})
    with pytest.raises(ValueError, match="gate_margin \\(-1.0\\)"):
        SPAARS("MlpPolicy", "hopper-medium", skill_model=cvae, gate_margin=-1.0)
    with pytest.raises(ValueError, match="gate_sigma_max \\(-2.0\\)"):
        SPAARS("MlpPolicy", "hopper-medium", skill_model=cvae, gate_sigma_max=-2.0)
    with pytest.raises(ValueError, match="Unknown variant 'blend'"):
        SPAARS("MlpPolicy", "hopper-medium", skill_model=cvae, variant="blend")


@pytest.mark.parametrize("setting, message", [
    ({"alpha_kind": "cosin"}, "Unknown alpha_kind 'cosin'"),
    ({"latent_ent_coef": "prio"}, "latent_ent_coef 'prio'"),
    ({"latent_ent_coef": -0.1}, "latent_ent_coef -0.1"),
    ({"latent_target_entropy": "maybe"}, "latent_target_entropy 'maybe'"),
    ({"handover_reference": "best"}, "Unknown handover_reference 'best'"),
    ({"handover_reference": "accepted"}, "handover_reference sets what the hand-over guard tests or moves"),
    ({"handover_early_pass": True}, "handover_early_pass decides the hand-over guard's windows"),
    ({"policy_kwargs": {"n_critic": 5}}, r"policy_kwargs \['n_critic'\] are not arguments of SPAARSPolicy"),
])
def test_bad_settings_fail_before_phase_0_pretrains(isolated_data_dirs, setting, message):
    # No dataset on disk: a setting checked only after Phase 0 would fail on the missing dataset instead (or, with
    # one, after minutes of CVAE training).
    with pytest.raises(ValueError, match=message):
        SPAARS("MlpPolicy", "hopper-medium", skill_model=None, **setting)


def anchored_gaps(tmp_path, alpha=None, **settings):
    """pi_raw's distance from Dec(pi_z(s), s) when Phase 2 starts and after 300 of its updates, unanchored and
    anchored (``raw_anchor_coef`` 0 and 10); each run logs the anchor's penalty exactly when it is on."""
    gaps = {}
    for coef in (0.0, 10.0):
        model = hopper_spaars(raw_anchor_coef=coef, **settings)
        model.set_logger(configure(str(tmp_path / str(coef)), ["csv"]))
        model.learn(300)  # Phase 1 (the gate's lockout): pi_raw cloned onto the decoded actions
        model.start_phase(2, "test")
        if alpha is not None:
            model.set_alpha(alpha)
        obs = model.replay_buffer.sample(256).observations.float()

        def gap() -> float:
            with th.no_grad():
                _, _, a_z = model.policy.latent_action(obs, deterministic=True)
                return float((model.actor(obs, deterministic=True) - a_z).norm(dim=-1).mean())

        before = gap()
        model.train(300, batch_size=64)
        gaps[coef] = (before, gap())
        model.logger.dump(model.num_timesteps)
        logged = list(csv.DictReader(open(tmp_path / str(coef) / "progress.csv")))[-1]
        assert ("train/anchor_penalty" in logged) == (coef > 0)
    (before, free), (_, anchored) = gaps[0.0], gaps[10.0]
    return before, free, anchored


def test_raw_anchor_holds_pi_raw_near_the_latent_actor_while_alpha_ramps(tmp_path):
    before, free, anchored = anchored_gaps(tmp_path)
    assert free > 1.5 * before and anchored < before  # SAC alone drifts off the latent actor; the anchor pulls back
    with pytest.raises(ValueError, match="raw_anchor_coef must be >= 0"):
        hopper_spaars(raw_anchor_coef=-1.0)


def test_gate_anchor_holds_pi_raw_near_the_latent_actor_at_full_weight_through_its_phase_2(tmp_path):
    # The schedule's anchor fades with (1 - alpha); the gate's keeps its weight (alpha is 1 here, the paper's gate).
    assert anchor_weight(0.4, 1.0, 2, "latent_actor", "schedule") == 0.0
    assert anchor_weight(0.4, 1.0, 2, "latent_actor", "gate") == 0.4 and anchor_weight(0.4, 1.0, 1, "latent_actor", "gate") == 0.0
    before, free, anchored = anchored_gaps(tmp_path, alpha=1.0, variant="gate", warmup_steps=10_000, gate_latent="frozen")
    assert free > 1.5 * before and anchored < before


def test_trailing_anchor_keeps_pulling_pi_raw_after_alpha_reaches_1(tmp_path):
    obs = observations(256, seed=1)
    drift, handed = {}, {}
    for target in ("latent_actor", "trailing"):
        model = hopper_spaars(raw_anchor_coef=100.0, raw_anchor_target=target)
        model.set_logger(configure(str(tmp_path / target), ["csv"]))
        model.learn(300)
        model.start_phase(2, "test")
        model.start_phase(3, "test")  # alpha = 1: the "latent_actor" anchor weighs 0
        with th.no_grad():
            handed[target] = model.actor(obs, deterministic=True)
        model.train(300, batch_size=64)  # num_timesteps stands still: pi_bar stays at the pi_raw handed over
        with th.no_grad():
            drift[target] = float((model.actor(obs, deterministic=True) - handed[target]).norm(dim=-1).mean())
        model.logger.dump(model.num_timesteps)
        logged = list(csv.DictReader(open(tmp_path / target / "progress.csv")))[-1]
        assert ("train/anchor_penalty" in logged) == (target == "trailing")
    assert drift["trailing"] < 0.6 * drift["latent_actor"]  # held where it was handed over, not free to wander

    # pi_bar follows pi_raw at trailing_rate: (1 - r) pi_bar + r pi_raw, r = env steps / alpha_steps.
    policy = model.policy
    before = [p.clone() for p in policy.trailing_actor.parameters()]
    model.num_timesteps += model.alpha_steps // 4
    model.train(1, batch_size=64)
    for old, new, raw in zip(before, policy.trailing_actor.parameters(), policy.actor.parameters()):
        th.testing.assert_close(new, 0.75 * old + 0.25 * raw)
    assert not any(p.requires_grad for p in policy.trailing_actor.parameters())

    # Saved and loaded with it; a model saved without it gets one, starting at its pi_raw.
    model.save(tmp_path / "trailing.zip")
    loaded = SPAARS.load(tmp_path / "trailing.zip")
    for a, b in zip(policy.trailing_actor.parameters(), loaded.policy.trailing_actor.parameters()):
        th.testing.assert_close(a, b)
    plain = hopper_spaars(raw_anchor_coef=0.4)
    plain.save(tmp_path / "plain.zip")
    assert plain.policy.trailing_actor is None
    switched = SPAARS.load(tmp_path / "plain.zip", raw_anchor_target="trailing")
    for a, b in zip(switched.policy.actor.parameters(), switched.policy.trailing_actor.parameters()):
        th.testing.assert_close(a, b)
    # The hand-over guard's rollback restarts pi_bar at the restored pi_raw (it had followed the rejected candidate).
    from sb3_spaars.spaars.curriculum import WindowVerdict

    guarded = hopper_spaars(raw_anchor_coef=0.4, raw_anchor_target="trailing", handover_guard=True)
    guarded.set_logger(configure(str(tmp_path / "guarded"), ["csv"]))
    guarded.start_phase(2, "test")
    with th.no_grad():
        for p in guarded.policy.trailing_actor.parameters():
            p.add_(1.0)
    guarded.num_timesteps += 10
    guarded.handover_decided(WindowVerdict(passed=False, mean=0.0, margin=0.0, reference=False))
    for raw, bar in zip(guarded.policy.actor.parameters(), guarded.policy.trailing_actor.parameters()):
        th.testing.assert_close(raw, bar)
    assert guarded.trailing_since == guarded.num_timesteps
    with pytest.raises(ValueError, match="set raw_anchor_coef > 0"):
        hopper_spaars(raw_anchor_target="trailing")
    with pytest.raises(ValueError, match="needs pi_bar"):
        hopper_spaars(raw_anchor_coef=0.4, raw_anchor_target="trailing", policy_kwargs={"keep_trailing_raw": False})
    with pytest.raises(ValueError, match="Unknown raw_anchor_target"):
        hopper_spaars(raw_anchor_coef=0.4, raw_anchor_target="average")
    hopper_spaars(raw_anchor_coef=0.0).save(tmp_path / "off.zip")
    with pytest.raises(ValueError, match="set raw_anchor_coef > 0"):
        SPAARS.load(tmp_path / "off.zip", raw_anchor_target="trailing")


def test_accepted_anchor_holds_pi_raw_at_the_guards_accepted_copy(tmp_path):
    from sb3_spaars.spaars.curriculum import WindowVerdict

    obs = observations(256, seed=2)
    model = hopper_spaars(raw_anchor_coef=100.0, raw_anchor_target="accepted", handover_guard=True)
    model.set_logger(configure(str(tmp_path / "accepted"), ["csv"]))
    model.learn(300)
    model.start_phase(2, "test")  # the guard accepts the pi_raw handed over
    model.handover_windows.reference = 0.0  # the reference window is over: pi_raw trains
    policy = model.policy
    with th.no_grad():
        accepted = policy.accepted_actor(obs, deterministic=True)
        a_z = policy.latent_action(obs, deterministic=True)[2]
        th.testing.assert_close(model.anchor_target(obs, None, 0.25), 0.75 * a_z + 0.25 * accepted)
        th.testing.assert_close(model.anchor_target(obs, None, 1.0), accepted)
    model.set_alpha(1.0)
    model.train(300, batch_size=64)
    with th.no_grad():
        held = float((policy.actor(obs, deterministic=True) - accepted).norm(dim=-1).mean())
    free = hopper_spaars(raw_anchor_coef=100.0, handover_guard=True)  # the fading anchor weighs 0 at alpha = 1
    free.set_logger(configure(str(tmp_path / "free"), ["csv"]))
    free.learn(300)
    free.start_phase(2, "test")
    free.handover_windows.reference = 0.0
    free.set_alpha(1.0)
    with th.no_grad():
        handed = free.actor(obs, deterministic=True)
    free.train(300, batch_size=64)
    with th.no_grad():
        wandered = float((free.actor(obs, deterministic=True) - handed).norm(dim=-1).mean())
    assert held < 0.6 * wandered
    # The target moves only where the guard accepts: a passed window's candidate becomes it, a failure keeps it.
    before = [p.clone() for p in policy.accepted_actor.parameters()]
    model.handover_decided(WindowVerdict(passed=False, mean=0.0, margin=0.0, reference=False))
    for old, new in zip(before, policy.accepted_actor.parameters()):
        th.testing.assert_close(old, new)
    model.train(50, batch_size=64)  # the next window's candidate is snapshotted when this one is decided
    model.handover_decided(WindowVerdict(passed=True, mean=0.0, margin=0.0, reference=False))
    candidate = [p.clone() for p in policy.candidate("raw").parameters()]
    with th.no_grad():  # a snapshot taken right after training steps plays (its cached distribution was not copied)
        assert policy.candidate("raw")(obs, deterministic=True).shape == (256, 3)
    model.handover_decided(WindowVerdict(passed=True, mean=0.0, margin=0.0, reference=False))
    for cand, new in zip(candidate, policy.accepted_actor.parameters()):
        th.testing.assert_close(cand, new)
    assert any(not th.equal(old, new) for old, new in zip(before, policy.accepted_actor.parameters()))
    with th.no_grad():
        th.testing.assert_close(model.anchor_target(obs, None, 1.0), policy.accepted_actor(obs, deterministic=True))
    with pytest.raises(ValueError, match="set handover_guard=True"):
        hopper_spaars(raw_anchor_coef=0.4, raw_anchor_target="accepted")
    with pytest.raises(ValueError, match="keeps an accepted copy"):  # refused before Phase 1 runs, not at its end
        hopper_spaars(handover_guard=True, policy_kwargs={"keep_accepted_raw": False})
    hopper_spaars(raw_anchor_coef=0.4).save(tmp_path / "unguarded.zip")
    with pytest.raises(ValueError, match="set handover_guard=True"):
        SPAARS.load(tmp_path / "unguarded.zip", raw_anchor_target="accepted")
    guarded = SPAARS.load(tmp_path / "unguarded.zip", raw_anchor_target="accepted", handover_guard=True)
    assert guarded.raw_anchor_target == "accepted" and guarded.policy.accepted_actor is not None


def test_offline_data_seeds_the_buffer():
    from sb3_spaars.data import OfflineDataset

    n = 300
    rng = np.random.default_rng(0)
    dataset = OfflineDataset(rng.normal(size=(n, 11)), rng.uniform(-1, 1, (n, 3)), rng.normal(size=n), rng.normal(size=(n, 11)),
                             np.arange(n) % 100 == 99, np.zeros(n, dtype=bool))
    model = hopper_spaars(offline_data=dataset)
    assert model.replay_buffer.pos == n
    np.testing.assert_allclose(model.replay_buffer.actions[:n, 0], dataset["actions"], atol=1e-6)
    assert model.replay_buffer.dones[:n, 0].sum() == 3


def test_short_learn_logs_the_internals(tmp_path):
    model = hopper_spaars(max_phase1_steps=300, alpha_steps=200, variant="schedule")
    model.set_logger(configure(str(tmp_path), ["csv"]))
    model.learn(700, log_interval=1)
    assert [p for _, p, _ in model.phase_log] == [2, 3]
    rows = list(csv.DictReader(open(tmp_path / "progress.csv")))
    columns = set(rows[0])
    for key in ("spaars/phase", "spaars/alpha", "spaars/manifold_distance", "train/bc_loss", "train/intrinsic_reward",
                "train/critic_loss", "train/latent_actor_loss", "train/latent_ent_coef", "train/actor_loss", "spaars/rnd_ema"):
        assert key in columns, key
    distances = [float(r["spaars/manifold_distance"]) for r in rows if r["spaars/manifold_distance"]]
    assert distances[0] == pytest.approx(0.0, abs=1e-6)  # Phase 1 acts on the manifold
    assert max(distances) > 0.0  # the blend and pi_raw leave it


def test_gate_variant_learns_and_logs_gate_statistics(tmp_path):
    model = hopper_spaars(variant="gate", warmup_steps=200, policy_kwargs={"n_critics": 5})
    model.set_logger(configure(str(tmp_path), ["csv"]))
    model.learn(500, log_interval=1)
    rows = list(csv.DictReader(open(tmp_path / "progress.csv")))
    assert [(step, phase) for step, phase, _ in model.phase_log] == [(200, 2)]  # the lockout, then the gate
    assert model.gate_tally[1] == 500 - 200  # one gate decision per step after the lockout, none before
    gated = [r for r in rows if r.get("spaars/gate_fire_rate")]
    assert gated and min(int(r["time/total_timesteps"]) for r in gated) > 200
    assert any(r.get("spaars/a_exploit_min") for r in rows) and any(r.get("spaars/sigma_raw") for r in rows)


def test_temporal_skills_hold_z_and_the_gate_for_h_steps():
    from sb3_spaars.skills import OPAL

    space = gym.make("hopper-medium").action_space
    opal = OPAL(11, 3, 2, space.low, space.high, horizon=3, hidden=(16,), gru_hidden=8, gru_layers=1)
    model = hopper_spaars(skill_model=opal, variant="gate", warmup_steps=10**6)
    policy, obs = model.policy, observations(4)
    held = []
    with th.no_grad():
        for _ in range(4):
            out = policy.act(obs)
            held.append(policy._held["rollout"]["z"].clone())
            th.testing.assert_close(out.action, policy.to_unit_scale(opal.decode(held[-1], obs)))  # Phase 1: Dec(z, s)
    assert th.equal(held[0], held[1]) and th.equal(held[1], held[2])  # one z for the H = 3 window
    assert not th.equal(held[2], held[3])  # a fresh z at the next window
    policy.end_windows(np.array([True, False, False, False]))
    with th.no_grad():
        policy.act(obs)
    assert not th.equal(policy._held["rollout"]["z"][0], held[3][0]) and th.equal(policy._held["rollout"]["z"][1:], held[3][1:])
    # The gate's choice is held for the window too: test_update_step drives a gate that fires and one that refuses.


def test_the_gates_tallies_count_the_windows_held_choice_not_each_steps_own():
    from sb3_spaars.skills import OPAL

    space = gym.make("hopper-medium").action_space
    opal = OPAL(11, 3, 2, space.low, space.high, horizon=3, hidden=(16,), gru_hidden=8, gru_layers=1)
    model = hopper_spaars(skill_model=opal, variant="gate", warmup_steps=0, gate_sigma_max=1e9)
    model.start_phase(2, "test")
    policy, obs = model.policy, observations(4)
    policy.gate_margin = -1e9  # fires wherever sigma allows, and sigma_max allows all
    with th.no_grad():
        first = policy.act(obs)  # the window opens where the gate fires everywhere
        policy.gate_margin = 1e9  # now each step's own decision would refuse
        held = [policy.act(obs) for _ in range(2)]
        fresh = policy.act(obs)  # the next window
    assert first.gate.all() and all(out.gate.all() and out.uses_raw.all() for out in held)
    for out in held:  # executed: pi_raw's action, as the window decided
        th.testing.assert_close(out.action, out.a_raw)
        assert out.q_values is None
    assert not fresh.gate.any()
    th.testing.assert_close(fresh.action, fresh.a_z)
    for out in (first, *held, fresh):
        model._record_rollout(out)
    assert model.gate_tally.tolist() == [12, 16]  # three steps of a window that fired on all 4 envs, then one that did not


def test_predict_holds_its_own_windows_and_restarts_them_at_episode_start():
    from sb3_spaars.skills import OPAL

    space = gym.make("hopper-medium").action_space
    opal = OPAL(11, 3, 2, space.low, space.high, horizon=3, hidden=(16,), gru_hidden=8, gru_layers=1)
    model = hopper_spaars(skill_model=opal)
    policy, obs = model.policy, observations(4)
    with th.no_grad():
        policy.act(obs)  # training's window: one z for 3 steps
    rollout = {key: value.copy() if isinstance(value, np.ndarray) else value.clone() for key, value in policy._held["rollout"].items()}
    for _ in range(4):  # an evaluation in between must not move training's window
        model.predict(obs.numpy())
    assert th.equal(policy._held["rollout"]["z"], rollout["z"]) and np.array_equal(policy._held["rollout"]["left"], rollout["left"])
    z_before = policy._held["predict"]["z"].clone()
    model.predict(obs.numpy(), episode_start=np.array([True, False, False, False]))  # env 0 starts a new episode
    z_after = policy._held["predict"]["z"]
    assert not th.equal(z_after[0], z_before[0]) and th.equal(z_after[1:], z_before[1:])
    action, _ = model.predict(obs[0].numpy(), episode_start=np.array([True]))  # one env now, as evaluate_policy has
    assert action.shape == (3,) and policy._held["predict"]["z"].shape == (1, 2)


def test_phase_0_pretrains_a_cvae_on_the_task_dataset_when_none_is_given(isolated_data_dirs):
    from test_data import write_d4rl_hdf5

    folder = isolated_data_dirs / "home" / ".d4rl" / "datasets"
    folder.mkdir(parents=True)
    write_d4rl_hdf5(folder / "hopper_medium-v2.hdf5", n=1000, episode_len=100)
    model = SPAARS("MlpPolicy", "hopper-medium", skill_model=None, policy_kwargs={"net_arch": [16]}, offline_data=True,
                   skill_kwargs={"steps": 20, "batch_size": 64, "hidden": (8,), "progress_bar": False})
    assert model.replay_buffer.pos == 1000 - 10  # the task's dataset, less the rows D4RL's layout drops at timeouts
    skill = model.policy.skill_model
    assert skill.kind == "cvae" and skill.latent_dim == 2 and skill.frozen
    assert skill.train_report["dataset"]["source"] == "d4rl-hdf5" and skill.train_report["steps"] == 20
    temporal = SPAARS("MlpPolicy", "hopper-medium", skill_model=None, policy_kwargs={"net_arch": [16]}, variant="gate",
                      skill_kwargs={"kind": "opal", "horizon": 4, "latent_dim": 2, "steps": 10, "batch_size": 32, "hidden": (8,),
                                    "progress_bar": False})
    assert temporal.policy.skill_model.kind == "opal" and temporal.policy.skill_model.horizon == 4


def test_critic_pretraining_runs_before_the_first_rollout():
    from sb3_spaars.data import OfflineDataset

    n = 300
    rng = np.random.default_rng(1)
    dataset = OfflineDataset(rng.normal(size=(n, 11)), rng.uniform(-1, 1, (n, 3)), rng.normal(size=n), rng.normal(size=(n, 11)),
                             np.zeros(n, dtype=bool), np.arange(n) % 100 == 99)
    model = hopper_spaars(offline_data=dataset, critic_pretrain_steps=40)
    actor_before = [p.clone() for p in model.policy.latent_actor.parameters()]
    critic_before = [p.clone() for p in model.policy.critic.parameters()]
    model.learn(1)
    assert model.critic_pretrained and model._n_updates == 40
    assert all(th.equal(a, b) for a, b in zip(actor_before, model.policy.latent_actor.parameters()))  # actors untouched
    assert not all(th.equal(a, b) for a, b in zip(critic_before, model.policy.critic.parameters()))


def test_fixed_temperatures_stay_fixed(tmp_path):
    model = hopper_spaars(ent_coef=0.05, latent_ent_coef=0.2, max_phase1_steps=100, alpha_steps=50)
    model.learn(250)
    assert model.phase == 3
    assert float(model.log_ent_coef.exp()) == pytest.approx(0.05)  # never stepped, and not overwritten at the handover
    assert float(model.log_latent_ent_coef.exp()) == pytest.approx(0.2)
    model.save(tmp_path / "fixed.zip")
    assert float(SPAARS.load(tmp_path / "fixed.zip").log_ent_coef.exp()) == pytest.approx(0.05)


def test_latent_actor_log_prob_is_the_change_of_variables_density():
    """z = mu_p(s) + c sigma_p(s) tanh(u), u ~ N(m(s), s(s)): its density is torch's transformed distribution's."""
    model = hopper_spaars()
    actor = model.policy.latent_actor
    th.manual_seed(3)
    with th.no_grad():
        for param in actor.trunk.parameters():  # away from the zero init, so m(s) and s(s) vary with s
            param.normal_(0.0, 0.3)
    obs = observations(256, seed=4)
    th.manual_seed(5)
    z, log_prob = actor.sample(obs)
    prior_mean, prior_log_std = model.policy.skill_model.prior(obs)
    mean, log_std = actor.trunk(obs).chunk(2, dim=-1)
    log_std = (log_std - np.log(actor.spread)).clamp(-20.0, 2.0)
    density = th.distributions.TransformedDistribution(
        th.distributions.Normal(mean, log_std.exp()),
        [th.distributions.TanhTransform(), th.distributions.AffineTransform(prior_mean, actor.spread * prior_log_std.exp())],
    )
    inside = (z.abs() < actor.bound - 1e-3).all(-1) & (((z - prior_mean) / (actor.spread * prior_log_std.exp())).abs() < 0.99).all(-1)
    assert inside.float().mean() > 0.5  # most samples are neither clamped to the box nor saturated
    expected = density.log_prob(z).sum(-1)
    th.testing.assert_close(log_prob[inside], expected[inside], rtol=1e-3, atol=1e-3)


def test_rnd_running_moments_match_numpy():
    from sb3_spaars.rnd import RND

    th.manual_seed(0)
    rnd = RND(6, hidden=(16,), output_dim=8)
    rng = np.random.default_rng(0)
    errors, bonuses = [], []
    for size in (17, 64, 5, 128):
        x = th.as_tensor(rng.normal(size=(size, 6)), dtype=th.float32)
        before = rnd.prediction_error(x).detach()  # what update() scores, before its own step
        previous_std = np.std(np.concatenate(errors)) if errors else None
        bonus, _ = rnd.update(x)
        errors.append(before.numpy())
        bonuses.append((bonus.numpy(), before.numpy(), previous_std))
    everything = np.concatenate(errors)
    assert float(rnd.err_count) == len(everything)
    np.testing.assert_allclose(float(rnd.err_mean), everything.mean(), rtol=1e-5)
    np.testing.assert_allclose(float(rnd.err_m2) / len(everything), everything.var(), rtol=1e-4)
    for bonus, raw, std in bonuses[1:]:  # the bonus is the error over the running std of every earlier error
        np.testing.assert_allclose(bonus, raw / std, rtol=1e-4)
    np.testing.assert_allclose(bonuses[0][0], bonuses[0][1])  # no statistics yet: the raw error


def test_actions_are_rescaled_between_env_bounds_and_sb3s_unit_box():
    """Pendulum's torque is in [-2, 2]: every place that moves an action between the env's scale and SB3's [-1, 1]."""
    from sb3_spaars.data import OfflineDataset

    env = gym.make("Pendulum-v1")
    th.manual_seed(0)
    cvae = CVAE(3, 1, 1, env.action_space.low, env.action_space.high, hidden=(16,), allow_large_latent=True)
    n, rng = 200, np.random.default_rng(0)
    dataset = OfflineDataset(rng.normal(size=(n, 3)), rng.uniform(-2, 2, (n, 1)), rng.normal(size=n), rng.normal(size=(n, 3)),
                             np.zeros(n, dtype=bool), np.arange(n) % 50 == 49)
    model = SPAARS("MlpPolicy", env, skill_model=cvae, offline_data=dataset, learning_starts=10, seed=0,
                   policy_kwargs={"net_arch": [16]})
    np.testing.assert_allclose(model.replay_buffer.actions[:n, 0], dataset["actions"] / 2.0, atol=1e-6)  # stored in [-1, 1]
    obs = th.as_tensor(10.0 * rng.normal(size=(64, 3)), dtype=th.float32)  # far out: the decoder spans [-2, 2]
    with th.no_grad():
        z, _, a_z = model.policy.latent_action(obs, deterministic=True)
        decoded = cvae.decode(z, obs)  # env scale
    assert decoded.abs().max() > 1.0  # the decoder uses the whole [-2, 2] range here, so a missing rescale would show
    th.testing.assert_close(a_z, decoded / 2.0)
    predicted, _ = model.predict(obs.numpy(), deterministic=True)  # back in the env's scale
    np.testing.assert_allclose(predicted, decoded.numpy(), rtol=1e-5, atol=1e-5)
    # The RND input embeds the executed action from its unit-scale buffer value, as the encoder was trained: env scale.
    th.testing.assert_close(model.policy.rnd_input(obs, a_z)[:, 3:], cvae.embed_step(obs, decoded))


def test_critic_layer_norm_is_an_opt_in_policy_setting_that_survives_save_load(tmp_path):
    plain = hopper_spaars()
    assert not plain.policy.critic.layer_norm and len(plain.policy.critic.norm_scales) == 0
    model = hopper_spaars(policy_kwargs={"critic_layer_norm": True, "n_critics": 3})
    for critic in (model.policy.critic, model.policy.critic_target):
        assert critic.layer_norm and critic.norm_scales[0].shape == (3, 1, 16)
    obs, actions = observations(8), th.zeros(8, 3)
    model.save(tmp_path / "ln.zip")
    loaded = SPAARS.load(tmp_path / "ln.zip")
    assert loaded.policy.critic.layer_norm
    th.testing.assert_close(loaded.policy.critic(obs, actions), model.policy.critic(obs, actions))


def test_prior_kl_charges_log_pi_minus_the_prior_density_whatever_the_priors_width():
    """latent_divergence="prior_kl": pi_z's charge is log pi_z(z|s) - log p(z|s), which (unlike log pi_z) does not
    move when the prior widens: the entropy bonus for wide-prior states is gone."""
    model = hopper_spaars(latent_divergence="prior_kl", latent_target_kl=1.0)
    actor = model.policy.latent_actor
    assert actor.relative_to_prior
    th.manual_seed(3)
    with th.no_grad():
        for param in actor.trunk.parameters():
            param.normal_(0.0, 0.3)
    obs = observations(256, seed=4)
    prior_mean, prior_log_std = model.policy.skill_model.prior(obs)

    def draw(log_std_shift):
        actor._prior = lambda o: (prior_mean, prior_log_std + log_std_shift)
        actor.relative_to_prior = False
        th.manual_seed(5)
        z, log_pi = actor.sample(obs)
        actor.relative_to_prior = True
        th.manual_seed(5)
        _, ratio = actor.sample(obs)
        return z, log_pi, ratio

    z, log_pi, ratio = draw(0.0)
    log_prior = th.distributions.Normal(prior_mean, prior_log_std.exp()).log_prob(z).sum(-1)
    unsaturated = (((z - prior_mean) / (actor.spread * prior_log_std.exp())).abs() < 0.99).all(-1)  # 1e-6 in log|det|
    inside = (z.abs() < actor.bound - 1e-3).all(-1) & unsaturated
    assert inside.float().mean() > 0.5
    th.testing.assert_close(ratio[inside], (log_pi - log_prior)[inside], rtol=1e-4, atol=1e-4)
    z_wide, log_pi_wide, ratio_wide = draw(-0.5)  # a narrower prior (the box clamps no more samples)
    inside &= (z_wide.abs() < actor.bound - 1e-3).all(-1)
    th.testing.assert_close(log_pi_wide[inside], log_pi[inside] + 0.5 * 2, rtol=1e-4, atol=1e-4)  # k = 2 dims
    th.testing.assert_close(ratio_wide[inside], ratio[inside], rtol=1e-4, atol=1e-4)


def test_prior_kl_temperature_steers_toward_the_target_kl(tmp_path):
    """The latent temperature rises while KL(pi_z || p) is above its target and falls while it is below."""
    ends = {}
    for target in (0.01, 50.0):
        model = hopper_spaars(latent_divergence="prior_kl", latent_target_kl=target, latent_ent_coef="auto_0.5")
        model.learn(300)
        ends[target] = float(model.log_latent_ent_coef.exp())
    assert ends[0.01] > 0.5 > ends[50.0]
    model.save(tmp_path / "kl.zip")
    loaded = SPAARS.load(tmp_path / "kl.zip")
    assert loaded.policy.latent_actor.relative_to_prior and loaded.target_kl() == 50.0
    assert loaded.target_latent_entropy == -50.0


def test_start_kl_charges_pi_zs_kl_to_the_pi_z_it_started_with(tmp_path):
    """latent_divergence="start_kl": the charge log pi_z - log pi_z^0 is 0 while pi_z is its start, its mean is the
    Gaussians' KL once pi_z moves, pi_z^0 never trains, and both survive save and load."""
    model = hopper_spaars(latent_divergence="start_kl", latent_target_kl=1.0)
    actor, obs = model.policy.latent_actor, observations(4096, seed=4)
    assert actor.start_trunk is not None and all(not p.requires_grad for p in actor.start_trunk.parameters())
    stepped = {id(p) for group in actor.optimizer.param_groups for p in group["params"]}
    assert stepped == {id(p) for p in actor.trunk.parameters()}  # the optimizer steps pi_z, not pi_z^0
    with th.no_grad():
        assert actor.sample(obs)[1].abs().max() == 0.0
        for param in actor.trunk.parameters():
            param.add_(0.05 * th.randn_like(param))
        mean, log_std = actor.mean_log_std(actor.trunk, obs)
        start_mean, start_log_std = actor.mean_log_std(actor.start_trunk, obs)
        kl = th.distributions.kl_divergence(th.distributions.Normal(mean, log_std.exp()),
                                            th.distributions.Normal(start_mean, start_log_std.exp())).sum(-1)
        th.manual_seed(0)
        estimate = th.stack([actor.sample(obs)[1] for _ in range(50)]).mean(0)
    assert kl.mean() > 0.05
    th.testing.assert_close(estimate.mean(), kl.mean(), rtol=0.05, atol=0.01)  # the squash's Jacobian cancels
    start = {k: v.clone() for k, v in actor.start_trunk.state_dict().items()}
    model.learn(300)
    assert all(th.equal(v, actor.start_trunk.state_dict()[k]) for k, v in start.items())
    assert model.target_latent_entropy == -1.0  # the temperature steers the KL toward latent_target_kl
    model.save(tmp_path / "start.zip")
    loaded = SPAARS.load(tmp_path / "start.zip")
    th.manual_seed(1)
    expected = model.policy.latent_actor.sample(obs)[1]
    th.manual_seed(1)
    th.testing.assert_close(loaded.policy.latent_actor.sample(obs)[1], expected)
    with pytest.raises(ValueError, match="latent_kl_ramp"):
        hopper_spaars(latent_divergence="start_kl", latent_target_kl=1.0, latent_kl_ramp="linear")


def test_prior_kl_target_posterior_reads_the_skill_models_report():
    cvae = hopper_cvae()
    cvae.train_report = {"kl_per_dim": [0.5, 0.25]}
    assert hopper_spaars(skill_model=cvae, latent_divergence="prior_kl").target_kl() == pytest.approx(0.75)
    with pytest.raises(ValueError, match="has none .* give latent_target_kl in nats"):
        hopper_spaars(latent_divergence="prior_kl")  # a skill model with no training report
    assert hopper_spaars().policy.latent_actor.relative_to_prior is False  # the paper's entropy by default


def test_latent_kl_ramp_widens_the_target_over_phase1_and_saves():
    """latent_kl_ramp: the target KL is 0 at the first rollout, grows linearly with the env steps and reaches
    latent_target_kl at max_phase1_steps; without the ramp it is the full target from the start."""
    assert [latent_kl_budget(2.0, step, 100) for step in (0, 25, 100, 400)] == [0.0, 0.5, 2.0, 2.0]
    model = hopper_spaars(latent_divergence="prior_kl", latent_target_kl=2.0, latent_kl_ramp=True, max_phase1_steps=400)
    model.learn(200)
    assert model.target_latent_entropy == pytest.approx(-2.0 * model.num_timesteps / 400, abs=2.0 / 400)
    assert hopper_spaars(latent_divergence="prior_kl", latent_target_kl=2.0).target_latent_entropy == -2.0
    with pytest.raises(ValueError, match="latent_kl_ramp ramps the KL target of latent_divergence='prior_kl'"):
        hopper_spaars(latent_kl_ramp=True)
    # At the hand-over pi_raw's SAC keeps its own initial temperature: pi_z's coefficient weighs a KL, not an entropy.
    model.log_latent_ent_coef.data.fill_(1.5)
    before = float(model.log_ent_coef)
    model.start_phase(2, "test")
    assert float(model.log_ent_coef) == before != 1.5
    paper = hopper_spaars()  # the paper's entropy: pi_raw starts from pi_z's temperature
    paper.log_latent_ent_coef.data.fill_(-0.7)
    paper.start_phase(2, "test")
    assert float(paper.log_ent_coef) == pytest.approx(-0.7)


def test_kl_trust_region_grows_on_returns_at_least_the_reference_and_shrinks_below():
    step = dict(floor=0.1, ceiling=1.0, factor=1.5)
    assert latent_kl_trust_region(0.2, 10.0, 10.0, **step) == pytest.approx(0.3)
    assert latent_kl_trust_region(0.3, 9.9, 10.0, **step) == pytest.approx(0.2)
    assert latent_kl_trust_region(0.12, 0.0, 10.0, **step) == 0.1  # never below where pi_z started
    assert latent_kl_trust_region(0.9, 50.0, 10.0, **step) == 1.0  # nor above latent_target_kl
    assert latent_kl_trust_region(0.3, 9.0, 10.0, **step, margin=1.5) == pytest.approx(0.45)  # within the margin
    assert latent_kl_trust_region(0.3, 8.0, 10.0, **step, margin=1.5) == pytest.approx(0.2)


def test_latent_kl_ramp_returns_follows_the_monitors_episode_returns_and_saves(tmp_path):
    """latent_kl_ramp="returns": the budget starts at pi_z's first measured KL, the first window of Monitor returns is
    the reference, and each later window moves the budget by 1.5x; replaying the same returns gives the same budget."""
    model = hopper_spaars(latent_divergence="prior_kl", latent_target_kl=5.0, latent_kl_ramp="returns",
                          latent_kl_window=3, latent_kl_tolerance=1.0, learning_starts=0, max_phase1_steps=10**6)  # fmt: skip
    assert model.target_latent_entropy is None  # measured at the first update
    model.learn(900)
    region = model.kl_trust_region
    returns = [info["r"] for info in model.ep_info_buffer]
    assert len(returns) >= 3 * region.window + 1 and region.reference == pytest.approx(np.mean(returns[:3]))

    def se(window):
        return np.std(window, ddof=1) / np.sqrt(len(window))

    budget, decisions = region.floor, 0
    for start in range(3, len(returns) - 2, 3):
        window = returns[start : start + 3]
        margin = np.hypot(se(window), se(returns[:3]))  # one standard error of the difference
        budget = latent_kl_trust_region(budget, np.mean(window), region.reference, region.floor, 5.0, 1.5, margin)
        decisions += 1
    assert decisions >= 2 and region.budget == pytest.approx(budget)
    assert model.target_latent_entropy == -region.budget and 0 < region.floor <= region.budget <= 5.0
    model.save(tmp_path / "trust.zip")
    loaded = SPAARS.load(tmp_path / "trust.zip", latent_kl_window=4, latent_kl_tolerance=2)
    assert loaded.kl_trust_region.budget == region.budget and loaded.kl_trust_region.window == 4
    assert loaded.kl_trust_region.tolerance == 2.0 and loaded.kl_trust_region.reference_se == region.reference_se > 0
    assert loaded.target_latent_entropy == -region.budget and loaded.kl_trust_region.returns == region.returns
    # The start is pi_z's KL on the first batch: a cap below it is where the budget starts and stays.
    capped = hopper_spaars(latent_divergence="prior_kl", latent_target_kl=0.01, latent_kl_ramp="returns",
                           latent_kl_window=3, learning_starts=0, max_phase1_steps=10**6)  # fmt: skip
    capped.learn(400)
    assert capped.kl_trust_region.floor == capped.kl_trust_region.budget == 0.01 < region.floor
    assert capped.target_latent_entropy == -0.01


class ProbeLog(BaseCallback):
    """Per step: whether env 0's episode is a probe, and whether the executed action is pi_z's decoded mode."""

    def _init_callback(self) -> None:
        self.steps: list[tuple[bool, bool]] = []
        self.episodes: list[tuple[bool, float]] = []

    def _on_step(self) -> bool:
        region = self.model.kl_trust_region
        obs = self.model.policy.obs_to_tensor(self.model._last_obs)[0]
        with th.no_grad():
            mode = self.model.policy.latent_action(obs, deterministic=True)[2].numpy()
        probe = bool(region.probing.shape == (1,) and region.probing[0])
        self.steps.append((probe, bool(np.allclose(mode, self.locals["buffer_actions"], atol=1e-6))))
        if self.locals["dones"][0]:
            self.episodes.append((probe, float(self.locals["infos"][0]["episode"]["r"])))
        return True


def test_latent_kl_evidence_mode_alternates_probe_episodes_played_by_the_mode_and_reads_only_them(tmp_path):
    """latent_kl_evidence="mode": every other Phase-1 episode pi_z acts by its mode (the evaluated policy) and only
    those returns move the trust region; the others are sampled as usual."""
    model = hopper_spaars(latent_divergence="prior_kl", latent_target_kl=5.0, latent_kl_ramp="returns",
                          latent_kl_window=2, latent_kl_evidence="mode", learning_starts=0, max_phase1_steps=10**6)  # fmt: skip
    log = ProbeLog()
    model.learn(900, callback=log)
    kinds = [probe for probe, _ in log.episodes]
    assert len(kinds) >= 6 and kinds == [i % 2 == 1 for i in range(len(kinds))]  # sampled, probe, sampled, ...
    probe_steps = [matches for probe, matches in log.steps if probe]
    sampled_steps = [matches for probe, matches in log.steps if not probe]
    assert probe_steps and all(probe_steps) and not any(sampled_steps)
    probe_returns = [ret for probe, ret in log.episodes if probe]
    assert model.kl_trust_region.reference == pytest.approx(np.mean(probe_returns[:2]))
    model.save(tmp_path / "mode.zip")
    loaded = SPAARS.load(tmp_path / "mode.zip")
    assert loaded.kl_trust_region.evidence == "mode"
    np.testing.assert_array_equal(loaded.kl_trust_region.probing, model.kl_trust_region.probing)


def weights(module):
    return {k: v.clone() for k, v in module.state_dict().items()}


def same_weights(a, b):
    return all(th.equal(a[k], b[k]) for k in a)


class DecisionLog(BaseCallback):
    """After every trust-region decision (it runs after the curriculum's callbacks): after a failure, is pi_z the
    accepted copy; after a pass, is the accepted copy the candidate the window's probes played (the snapshot taken at
    the decision before)? And is the next candidate pi_z as it now is?"""

    def _init_callback(self) -> None:
        self.decisions, self.failures, self.matched, self.candidate = 0, 0, [], None

    def _on_step(self) -> bool:
        region, policy = self.model.kl_trust_region, self.model.policy
        if self.candidate is None and "latent" in policy._candidates:
            self.candidate = weights(policy._candidates["latent"])
        if region.decisions > self.decisions:
            failed = region.failures > self.failures
            self.decisions, self.failures = region.decisions, region.failures
            accepted = weights(policy.accepted_latent_actor)
            expected = weights(policy.latent_actor) if failed else self.candidate
            self.candidate = weights(policy._candidates["latent"])
            self.matched.append(same_weights(accepted, expected)
                                and same_weights(self.candidate, weights(policy.latent_actor)))  # fmt: skip
        return True


class HoldLog(BaseCallback):
    """Per step: whether the trust region still lacks its reference, and whether pi_z still has its starting weights."""

    def _init_callback(self) -> None:
        self.start, self.steps = weights(self.model.policy.latent_actor), []

    def _on_step(self) -> bool:
        unchanged = same_weights(weights(self.model.policy.latent_actor), self.start)
        self.steps.append((self.model.kl_trust_region.reference is None, unchanged))
        return True


def test_latent_kl_rollback_holds_pi_z_still_until_the_starting_policy_has_set_the_reference():
    model = hopper_spaars(latent_divergence="prior_kl", latent_target_kl=5.0, latent_kl_ramp="returns", latent_kl_window=2,
                          latent_kl_evidence="mode", latent_kl_rollback=True, learning_starts=0, max_phase1_steps=10**6)  # fmt: skip
    log = HoldLog()
    model.learn(1200, callback=log)
    before = [unchanged for no_reference, unchanged in log.steps if no_reference]
    after = [unchanged for no_reference, unchanged in log.steps if not no_reference]
    assert len(before) > 20 and all(before)  # the reference window's probes play the starting pi_z
    assert after and not after[-1]  # then pi_z trains
    assert model.kl_trust_region.budget is not None  # the starting KL was measured while pi_z held still


@pytest.mark.parametrize("reference, passes", [(1e9, False), (-1e9, True)])
def test_latent_kl_rollback_restores_a_failed_pi_z_and_predict_plays_the_accepted_one(tmp_path, reference, passes):
    """latent_kl_rollback: a window that fails the trust region's test puts pi_z back to the accepted weights; one that
    passes makes pi_z's weights the accepted ones. predict plays the accepted pi_z in Phase 1, Phase 2 starts from it,
    and a saved model keeps it."""
    model = hopper_spaars(latent_divergence="prior_kl", latent_target_kl=5.0, latent_kl_ramp="returns", latent_kl_window=2,
                          latent_kl_tolerance=2.0, latent_kl_evidence="mode", latent_kl_rollback=True, learning_starts=0,
                          max_phase1_steps=10**6)  # fmt: skip
    start = weights(model.policy.latent_actor)
    model.kl_trust_region.reference = reference  # every window fails (passes) against it
    log = DecisionLog()
    model.learn(1200, callback=log)
    region, policy = model.kl_trust_region, model.policy
    assert region.decisions >= 2 and region.failures == (0 if passes else region.decisions)
    assert len(log.matched) == region.decisions and all(log.matched)
    accepted = weights(policy.accepted_latent_actor)
    assert same_weights(accepted, start) != passes  # never accepted: still the starting pi_z
    assert not same_weights(weights(policy.latent_actor), accepted)  # pi_z trained on after the last decision
    # The probes play the window's candidate by its mode; the other envs' episodes sample the training pi_z.
    probe_obs = th.as_tensor(observations(2))
    with th.no_grad():
        out = policy.act(probe_obs, deterministic=th.tensor([True, False]))
        z_c, _ = policy.candidate("latent").sample(probe_obs, True)
    np.testing.assert_allclose(out.z[0].numpy(), z_c[0].numpy(), atol=1e-6)
    obs = np.random.default_rng(0).normal(size=(8, 11)).astype(np.float32)
    obs_t = th.as_tensor(obs)
    with th.no_grad():
        accepted_mode = policy.to_env_scale(policy.latent_action(obs_t, True, accepted=True)[2]).numpy()
        current_mode = policy.to_env_scale(policy.latent_action(obs_t, True)[2]).numpy()
    action, _ = model.predict(obs, deterministic=True)
    np.testing.assert_allclose(action, accepted_mode, atol=1e-5)
    assert not np.allclose(action, current_mode, atol=1e-4)
    model.save(tmp_path / "rollback.zip")
    loaded = SPAARS.load(tmp_path / "rollback.zip")
    np.testing.assert_allclose(loaded.predict(obs, deterministic=True)[0], action, atol=1e-6)
    with pytest.raises(ValueError, match="loading cannot change it"):
        SPAARS.load(tmp_path / "rollback.zip", latent_kl_rollback=False)
    model.start_phase(2, "test")
    assert same_weights(weights(policy.latent_actor), accepted)


class GuardLog(BaseCallback):
    """The hand-over guard seen from outside: per step after Phase 1 whether its reference is still being measured and
    pi_raw still has Phase 2's starting weights; after each decision whether pi_raw equals the accepted copy and
    alpha the accepted alpha. ``reference``: replaces the measured reference (every window then fails or passes)."""

    def __init__(self, reference=None):
        super().__init__()
        self.reference = reference

    def _init_callback(self) -> None:
        self.start, self.steps, self.decisions, self.failures, self.matched, self.alphas = None, [], 0, 0, [], []
        self.candidate = None

    def _on_step(self) -> bool:
        model, policy = self.model, self.model.policy
        windows = model.handover_windows
        if model.phase < 2:
            return True
        if self.start is None:
            self.start = weights(policy.actor)
        if windows.reference is not None and self.reference is not None and windows.reference != self.reference:
            windows.reference = self.reference
        self.steps.append((windows.reference is None, same_weights(weights(policy.actor), self.start)))
        self.alphas.append(model.alpha)
        if windows.decisions > self.decisions:  # a failure restores the accepted; a pass accepts the last candidate
            failed = windows.failures > self.failures
            self.decisions, self.failures = windows.decisions, windows.failures
            expected = (weights(policy.actor), float(policy.alpha)) if failed else self.candidate
            self.matched.append(same_weights(weights(policy.accepted_actor), expected[0])
                                and float(policy.accepted_alpha) == expected[1])  # fmt: skip
        if "raw" in policy._candidates:
            self.candidate = (weights(policy._candidates["raw"]), float(policy._candidates["alpha"]))
        return True


@pytest.mark.parametrize("reference, passes", [(1e9, False), (-1e9, True)])
def test_handover_guard_ramps_alpha_on_evidence_and_predict_plays_the_accepted_blend(tmp_path, reference, passes):
    """handover_guard: pi_raw holds still while Phase 2's first probes measure the policy Phase 1 handed over; then
    alpha climbs at the schedule's rate, a failed window restores pi_raw and alpha to the accepted ones, a passed one
    accepts them, and Phase 3 comes only from a window passed at alpha = 1. predict plays the accepted blend."""
    model = hopper_spaars(handover_guard=True, latent_kl_window=2, learning_starts=0, max_phase1_steps=300,
                          alpha_steps=400)  # fmt: skip
    log = GuardLog(reference)
    model.learn(3000, callback=log)
    windows, policy = model.handover_windows, model.policy
    held = [unchanged for measuring, unchanged in log.steps if measuring]
    assert len(held) > 20 and all(held)  # the reference window's probes play what Phase 1 handed over
    assert windows.decisions >= 3 and windows.failures == (0 if passes else windows.decisions)
    assert len(log.matched) == windows.decisions and all(log.matched)
    if passes:
        assert model.phase == 3 and model.phase_log[-1][2] == "alpha reached 1 and passed the hand-over guard"
        assert float(policy.accepted_alpha) == 1.0
    else:  # alpha rises between windows, and every failure takes it back to 0
        assert model.phase == 2 and float(policy.accepted_alpha) == 0.0 and max(log.alphas) > 0.0
    obs = observations(8)
    obs_t = th.as_tensor(obs)
    with th.no_grad():
        a_z = policy.latent_action(obs_t, True)[2]
        accepted_blend = (1 - policy.accepted_alpha) * a_z + policy.accepted_alpha * policy.accepted_actor(obs_t, deterministic=True)
    action, _ = model.predict(obs, deterministic=True)
    np.testing.assert_allclose(action, policy.to_env_scale(accepted_blend).numpy(), atol=1e-5)
    model.save(tmp_path / "guard.zip")
    loaded = SPAARS.load(tmp_path / "guard.zip")
    np.testing.assert_allclose(loaded.predict(obs, deterministic=True)[0], action, atol=1e-6)
    assert loaded.handover_windows.reference == windows.reference and loaded.handover_guard
    # The open window restarts on a fresh candidate (snapshots are not saved): the loaded pi_raw where the ramp stands.
    assert loaded.handover_windows.returns == [] and loaded.handover_candidate_position == loaded.handover_position()
    assert same_weights(weights(loaded.policy.candidate("raw")), weights(loaded.policy.actor))
    with pytest.raises(ValueError, match="loading cannot turn it off"):
        SPAARS.load(tmp_path / "guard.zip", handover_guard=False)


@pytest.mark.parametrize("reference, passes", [(1e9, False), (-1e9, True)])
def test_guarded_gate_ramps_the_fired_states_blend_on_evidence(tmp_path, reference, passes):
    """handover_guard in the gate variant: after the lockout the reference window plays pi_z alone (alpha 0) with
    pi_raw held still; where the gate fires it executes the blend at the guarded alpha, which windows accept up to 1
    (the paper's gate) or take back; there is no Phase 3. predict plays the gate over the accepted pi_raw and alpha."""
    model = hopper_spaars(variant="gate", handover_guard=True, gate_margin=0.0, gate_sigma_max=1e9, latent_kl_window=2,
                          learning_starts=0, warmup_steps=300, alpha_steps=400)  # fmt: skip
    log = GuardLog(reference)
    model.learn(3000, callback=log)
    windows, policy = model.handover_windows, model.policy
    held = [unchanged for measuring, unchanged in log.steps if measuring]
    assert len(held) > 20 and all(held)
    assert windows.decisions >= 3 and windows.failures == (0 if passes else windows.decisions)
    assert len(log.matched) == windows.decisions and all(log.matched)
    assert model.phase == 2 and float(policy.accepted_alpha) == (1.0 if passes else 0.0)
    assert max(log.alphas) > 0.0 and model.gate_tally[0] > 0  # alpha moved, and the gate fired
    obs_t = observations(64)
    with th.no_grad():
        a_z = policy.latent_action(obs_t, True)[2]
        a_raw = policy.accepted_actor(obs_t, deterministic=True)
        fired = gate_fires(*exploitation_advantage(policy.critic(obs_t, a_raw), policy.critic(obs_t, a_z)), 0.0, 1e9)
        expected = th.where(fired.unsqueeze(-1), blend_action(a_z, a_raw, policy.accepted_alpha), a_z)
    action, _ = model.predict(obs_t.numpy(), deterministic=True)
    np.testing.assert_allclose(action, policy.to_env_scale(expected).numpy(), atol=1e-5)
    if not passes:  # nothing accepted: the deployed policy is pi_z alone wherever the gate fires
        np.testing.assert_allclose(action, policy.to_env_scale(a_z).numpy(), atol=1e-5)
    model.save(tmp_path / "gate.zip")
    np.testing.assert_allclose(SPAARS.load(tmp_path / "gate.zip").predict(obs_t.numpy(), deterministic=True)[0], action,
                               atol=1e-6)  # fmt: skip


def test_handover_reference_sets_the_guards_ratchet_and_survives_save_load(tmp_path):
    """handover_reference="accepted" makes the guard's windows ratchet (a passed window becomes the reference); it is
    saved, and a guarded model saved without it (the default "handover") takes it at load."""
    ratcheting = hopper_spaars(handover_guard=True, handover_reference="accepted")
    plain = hopper_spaars(handover_guard=True)
    assert ratcheting.handover_windows.ratchet and not plain.handover_windows.ratchet
    ratcheting.save(tmp_path / "ratchet.zip")
    plain.save(tmp_path / "plain.zip")
    assert SPAARS.load(tmp_path / "ratchet.zip").handover_windows.ratchet
    assert not SPAARS.load(tmp_path / "plain.zip").handover_windows.ratchet
    switched = SPAARS.load(tmp_path / "plain.zip", handover_reference="accepted")
    assert switched.handover_windows.ratchet and switched.handover_reference == "accepted"
    hopper_spaars().save(tmp_path / "unguarded.zip")
    with pytest.raises(ValueError, match="set handover_guard=True"):
        SPAARS.load(tmp_path / "unguarded.zip", handover_reference="accepted")
    guarded_at_load = SPAARS.load(tmp_path / "unguarded.zip", handover_guard=True, handover_reference="accepted")
    assert guarded_at_load.handover_windows.ratchet


def test_handover_early_pass_is_saved_and_may_change_at_load(tmp_path):
    """handover_early_pass sets the guard's windows' early_pass; it is saved, a guarded model may take it or drop it at
    load (it decides only the windows to come), a guard started at load takes it, and an unguarded model refuses it."""
    early = hopper_spaars(handover_guard=True, handover_early_pass=True)
    assert early.handover_windows.early_pass and not hopper_spaars(handover_guard=True).handover_early_pass
    early.save(tmp_path / "early.zip")
    assert SPAARS.load(tmp_path / "early.zip").handover_early_pass
    assert not SPAARS.load(tmp_path / "early.zip", handover_early_pass=False).handover_early_pass
    hopper_spaars().save(tmp_path / "unguarded.zip")
    with pytest.raises(ValueError, match="handover_early_pass decides the hand-over guard's windows"):
        SPAARS.load(tmp_path / "unguarded.zip", handover_early_pass=True)
    started = SPAARS.load(tmp_path / "unguarded.zip", handover_guard=True, handover_early_pass=True)
    assert started.handover_guard and started.handover_windows.early_pass


class LockoutLog(BaseCallback):
    """Records pi_z's weights and the KL trust region's decisions when the gate's lockout ends, and at every step
    whether pi_z still has its starting weights."""

    def _init_callback(self) -> None:
        self.start, self.at_lockout_end, self.decisions_at_end, self.unchanged_in_lockout = None, None, None, []

    def _on_step(self) -> bool:
        model = self.model
        if self.start is None:
            self.start = weights(model.policy.latent_actor)
        if model.phase == 1:
            self.unchanged_in_lockout.append(same_weights(weights(model.policy.latent_actor), self.start))
        elif self.at_lockout_end is None:
            self.at_lockout_end = weights(model.policy.latent_actor)
            self.decisions_at_end = model.kl_trust_region.decisions
            self.raw_at_end, self.temperature_at_end = weights(model.actor), float(model.log_latent_ent_coef.detach())
        return True


@pytest.mark.parametrize("warmup_steps", [30, 1500])
def test_the_gate_lockout_runs_the_kl_trust_region_and_its_rollback(warmup_steps):
    """The gate's lockout is its Phase 1: pi_z holds still until its probes measured it, the trust region then decides
    on windows of probes, and the gate starts from the accepted pi_z. After the lockout the region decides no more
    (the gate's episodes are not pi_z's alone) and pi_z trains at the budget it reached; a lockout shorter than one
    window hands the gate the starting pi_z, which then trains."""
    model = hopper_spaars(variant="gate", warmup_steps=warmup_steps, learning_starts=0, latent_divergence="prior_kl",
                          latent_target_kl=1.0, latent_kl_ramp="returns", latent_kl_evidence="mode",
                          latent_kl_tolerance=2.0, latent_kl_rollback=True, latent_kl_window=2)  # fmt: skip
    log = LockoutLog()
    model.learn(warmup_steps + 800, callback=log)
    region, policy = model.kl_trust_region, model.policy
    assert model.phase == 2 and log.at_lockout_end is not None
    assert same_weights(log.at_lockout_end, weights(policy.accepted_latent_actor))  # the gate starts from the accepted
    assert region.decisions == log.decisions_at_end  # no decision after the lockout
    assert not same_weights(weights(policy.latent_actor), log.at_lockout_end)  # pi_z trains under the gate
    if warmup_steps == 30:  # the lockout ended inside the reference window: nothing measured, nothing moved
        assert region.reference is None and all(log.unchanged_in_lockout)
        assert same_weights(log.at_lockout_end, log.start) and region.budget == region.floor
    else:
        assert region.reference is not None and region.decisions >= 1
        assert not all(log.unchanged_in_lockout) and log.unchanged_in_lockout[0]  # held, then trained


def test_gate_latent_frozen_keeps_the_lockouts_pi_z_and_its_temperature(tmp_path):
    """gate_latent="frozen": after the lockout pi_z and its temperature stay what the lockout handed over while
    pi_raw trains by SAC; the setting is saved, and a schedule model refuses it (its pi_z is frozen already)."""
    model = hopper_spaars(variant="gate", warmup_steps=300, learning_starts=0, gate_latent="frozen")
    log = LockoutLog()
    model.learn(900, callback=log)
    assert model.phase == 2 and log.at_lockout_end is not None
    assert not all(log.unchanged_in_lockout)  # pi_z trained during the lockout ...
    assert same_weights(weights(model.policy.latent_actor), log.at_lockout_end)  # ... and not after it
    assert float(model.log_latent_ent_coef) == log.temperature_at_end
    assert not same_weights(weights(model.actor), log.raw_at_end)  # pi_raw's SAC ran
    model.save(tmp_path / "frozen.zip")
    assert SPAARS.load(tmp_path / "frozen.zip").gate_latent == "frozen"
    with pytest.raises(ValueError, match="gate_latent acts on the gate variant"):
        hopper_spaars(gate_latent="frozen")
    hopper_spaars().save(tmp_path / "schedule.zip")
    with pytest.raises(ValueError, match="gate_latent acts on the gate variant"):
        SPAARS.load(tmp_path / "schedule.zip", gate_latent="frozen")
    with pytest.raises(ValueError, match="Unknown gate_latent 'fixed'"):
        hopper_spaars(variant="gate", gate_latent="fixed")


def test_gate_latent_guarded_keeps_the_trust_region_deciding_after_the_lockout(tmp_path):
    """gate_latent="guarded": the lockout ends inside the reference window, the window goes on under the gate (pi_z
    held until it closes), then pi_z trains and every later window accepts or rolls it back as in Phase 1; the probes
    play the candidate pi_z through the gate, predict plays the accepted pi_z, and the setting survives a save. It
    needs latent_kl_rollback and refuses the hand-over guard, whose windows would want the same probes."""
    model = hopper_spaars(variant="gate", warmup_steps=30, learning_starts=0, gate_latent="guarded", gate_margin=1e6,
                          latent_divergence="prior_kl", latent_target_kl=1.0, latent_kl_ramp="returns",
                          latent_kl_evidence="mode", latent_kl_tolerance=2.0, latent_kl_rollback=True, latent_kl_window=2)  # fmt: skip
    hold, decisions = HoldLog(), DecisionLog()
    model.learn(1500, callback=[hold, decisions])
    region, policy = model.kl_trust_region, model.policy
    assert model.phase == 2 and region.reference is not None and region.decisions >= 2  # decided under the gate
    assert len(decisions.matched) == region.decisions and all(decisions.matched)  # accept / roll back, as in Phase 1
    held = [unchanged for no_reference, unchanged in hold.steps if no_reference]
    assert len(held) > 30 and all(held)  # past the 30-step lockout, pi_z held until the reference window closed
    assert not same_weights(weights(policy.latent_actor), weights(policy.accepted_latent_actor))  # then it trained
    obs = np.random.default_rng(0).normal(size=(8, 11)).astype(np.float32)
    obs_t = th.as_tensor(obs)
    with th.no_grad():
        accepted_mode = policy.to_env_scale(policy.latent_action(obs_t, True, accepted=True)[2]).numpy()
        current_mode = policy.to_env_scale(policy.latent_action(obs_t, True)[2]).numpy()
        out = policy.act(obs_t[:2], deterministic=th.tensor([True, False]))
        z_c, _ = policy.candidate("latent").sample(obs_t[:2], True)
    np.testing.assert_allclose(out.z[0].numpy(), z_c[0].numpy(), atol=1e-6)  # the probe plays the candidate
    assert not out.gate.any()  # the margin keeps pi_raw out: what predict plays below is pi_z's
    action, _ = model.predict(obs, deterministic=True)
    np.testing.assert_allclose(action, accepted_mode, atol=1e-5)
    assert not np.allclose(action, current_mode, atol=1e-4)
    model.save(tmp_path / "guarded.zip")
    loaded = SPAARS.load(tmp_path / "guarded.zip")
    assert loaded.gate_latent == "guarded" and loaded.policy.guard_gated_latent
    np.testing.assert_allclose(loaded.predict(obs, deterministic=True)[0], action, atol=1e-6)
    trained = SPAARS.load(tmp_path / "guarded.zip", gate_latent="train")  # the setting may change at load
    assert not trained.policy.guard_gated_latent
    np.testing.assert_allclose(trained.predict(obs, deterministic=True)[0], current_mode, atol=1e-5)
    with pytest.raises(ValueError, match="set latent_kl_rollback=True"):
        hopper_spaars(variant="gate", gate_latent="guarded")
    with pytest.raises(ValueError, match="and not handover_guard"):
        hopper_spaars(variant="gate", gate_latent="guarded", latent_divergence="prior_kl", latent_kl_ramp="returns",
                      latent_kl_evidence="mode", latent_kl_rollback=True, handover_guard=True)  # fmt: skip


def test_handover_guard_can_be_turned_on_when_a_phase_1_checkpoint_is_loaded(tmp_path):
    """A hand-over replayed from a Phase-1 checkpoint with the guard on: the loaded policy gains pi_raw's accepted copy,
    the guard starts with Phase 2, and a save of the result reloads with the copy."""
    model = hopper_spaars(latent_kl_window=3, latent_kl_tolerance=1.5, max_phase1_steps=400)
    model.learn(200)
    model.save(tmp_path / "phase1.zip")
    loaded = SPAARS.load(tmp_path / "phase1.zip", env=gym.make("hopper-medium"), handover_guard=True)
    assert loaded.policy.accepted_actor is not None and loaded.phase == 1
    assert (loaded.handover_windows.window, loaded.handover_windows.tolerance) == (3, 1.5)
    loaded.learn(400, reset_num_timesteps=False)
    assert loaded.phase == 2 and loaded.handover_since >= loaded.phase_start >= 400  # the guard started with Phase 2
    assert loaded.handover_windows.reference is not None  # its probes measured what Phase 1 handed over
    loaded.save(tmp_path / "guarded.zip")
    again = SPAARS.load(tmp_path / "guarded.zip")
    assert again.handover_guard and again.policy.accepted_actor is not None
    obs = observations(4)
    np.testing.assert_allclose(again.predict(obs, deterministic=True)[0], loaded.predict(obs, deterministic=True)[0], atol=1e-6)


def test_latent_kl_ramp_returns_refuses_an_env_without_episode_returns():
    """A VecEnv that no Monitor wraps reports no episode return: the trust region would never move, so it says so."""
    bare = DummyVecEnv([lambda: gym.make("hopper-medium")])
    model = SPAARS("MlpPolicy", bare, skill_model=hopper_cvae(), latent_divergence="prior_kl", latent_target_kl=1.0,
                   latent_kl_ramp="returns", learning_starts=0, seed=0, policy_kwargs={"net_arch": [16]})  # fmt: skip
    with pytest.raises(RuntimeError, match="wrap it in stable_baselines3.common.monitor.Monitor"):
        model.learn(2000)


@pytest.mark.parametrize("setting, message", [
    ({"latent_kl_ramp": "exp"}, "Unknown latent_kl_ramp 'exp'"),
    ({"latent_kl_tolerance": -1}, "latent_kl_tolerance is a number of standard errors >= 0"),
    ({"latent_kl_evidence": "eval"}, "Unknown latent_kl_evidence 'eval'"),
    ({"latent_kl_evidence": "mode", "latent_divergence": "prior_kl", "latent_kl_ramp": "linear"},
     "latent_kl_evidence='mode' is evidence for latent_kl_ramp='returns'"),
    ({"latent_kl_rollback": True, "latent_kl_evidence": "training"}, "set latent_kl_evidence='mode' too"),
    ({"latent_divergence": "prior_kl", "latent_target_kl": 1.0, "latent_kl_window": 0}, "latent_kl_window must be at least"),
    ({"latent_divergence": "kl"}, "Unknown latent_divergence 'kl'"),
    ({"latent_target_kl": 0}, "latent_target_kl 0: give 'posterior' or a positive number"),
    ({"latent_target_kl": "prior"}, "latent_target_kl 'prior'"),
])
def test_bad_latent_divergence_settings_fail_at_construction(setting, message):
    with pytest.raises(ValueError, match=message):
        hopper_spaars(**setting)


def test_bc_onto_the_latent_actor_goes_below_the_buffer_actions_noise_floor():
    """bc_target="latent_actor" regresses pi_raw onto Dec(pi_z(s), s) at pi_z's mode: a function of s, so the loss can
    approach 0, where regressing onto pi_z's sampled (noisy) buffer actions keeps their spread as a floor."""
    gaps = {}
    for target in ("buffer", "latent_actor"):
        model = hopper_spaars(max_phase1_steps=10**6, learning_starts=100, bc_target=target)
        model.learn(700)
        data = model.replay_buffer.sample(512)
        obs = data.observations.float()
        th.testing.assert_close(
            model.bc_targets(obs, data.actions),
            data.actions if target == "buffer" else model.policy.latent_action(obs, deterministic=True)[2],
        )
        pi_raw = model.policy.actor(obs, deterministic=True)
        gaps[target] = float(((pi_raw - model.bc_targets(obs, data.actions)) ** 2).sum(-1).mean())
        gaps[target, "to_mode"] = float(((pi_raw - model.policy.latent_action(obs, deterministic=True)[2]) ** 2).sum(-1).mean())
    assert gaps["latent_actor"] < 0.5 * gaps["buffer"]
    assert gaps["latent_actor", "to_mode"] < gaps["buffer", "to_mode"]  # pi_raw is closer to what Proposition 3 assumes
    with pytest.raises(ValueError, match="Unknown bc_target 'mode'"):
        hopper_spaars(bc_target="mode")


def test_offline_ratio_splits_each_batch_between_the_datasets_rows_and_the_online_rows():
    from sb3_spaars.data import OfflineDataset

    n = 3000
    rng = np.random.default_rng(0)
    dataset = OfflineDataset(rng.normal(size=(n, 11)), rng.uniform(-1, 1, (n, 3)), np.full(n, 7.0), rng.normal(size=(n, 11)),
                             np.arange(n) % 100 == 99, np.zeros(n, dtype=bool))
    model = hopper_spaars(offline_data=dataset, offline_ratio=0.25, learning_starts=10)
    assert model.offline_rows == (0, n)
    assert (model.sample_batch(64)[0].rewards == 7.0).all()  # no online row yet: the dataset alone
    model.learn(60)  # 60 online rows beside 3000 offline ones
    from_dataset = (model.sample_batch(64)[0].rewards.squeeze(-1) == 7.0).tolist()  # hopper's rewards are never exactly 7
    assert from_dataset == [False] * 48 + [True] * 16  # online part first, then the offline quarter
    uniform = hopper_spaars(offline_data=dataset, learning_starts=10)
    uniform.learn(60)
    assert (uniform.sample_batch(256)[0].rewards == 7.0).float().mean() > 0.9  # the paper's buffer: ~2% online
    with pytest.raises(ValueError, match=r"offline_ratio must be None .* or in \[0, 1\), got 1.0"):
        hopper_spaars(offline_ratio=1.0)


def test_optimistic_offline_rewards_relabel_the_datasets_rows_from_the_online_rows_and_round_trip(tmp_path):
    from sb3_spaars.data import OfflineDataset

    n = 3000
    rng = np.random.default_rng(0)
    dataset = OfflineDataset(rng.normal(size=(n, 11)), rng.uniform(-1, 1, (n, 3)), np.full(n, 7.0), rng.normal(size=(n, 11)),
                             np.arange(n) % 100 == 99, np.zeros(n, dtype=bool))
    model = hopper_spaars(offline_data=dataset, offline_ratio=0.5, offline_reward="optimistic", learning_starts=10)
    assert (model.sample_batch(64)[0].rewards == 7.0).all()  # no online row yet: nothing to fit, the dataset's rewards
    rnd_coef, model.rnd_coef = model.rnd_coef, 0.0
    assert (model.critic_rewards(np.arange(*model.offline_rows)[:64]) == 7.0).all()  # nor labels in the critics' rewards
    model.rnd_coef = rnd_coef
    model.learn(60)
    data = model.sample_batch(64)[0]
    online, offline = data.rewards[:32, 0], data.rewards[32:, 0]
    assert not (online == 7.0).any() and not (offline == 7.0).any()  # hopper's rewards are never exactly 7
    x = th.cat([data.observations.float(), data.actions.float()], -1)[32:]
    with th.no_grad():
        lift = offline - model.labeller.reward_model(x)[:, 0]  # the label minus R_phi: the novelty bonus
    assert (lift > 0).all()  # optimistic: never below what the reward model predicts
    th.testing.assert_close(offline, model.labeller.label(data.observations[32:], data.actions[32:])[:, 0].to(offline.dtype))
    # The window advantage's rewards are the critic's: the labels on offline rows, the stored rewards on online ones.
    start, stop = model.offline_rows
    rows = np.array([start, start + 1, stop - 1, stop, stop + 1])
    buffer, model.rnd_coef = model.replay_buffer, 0.0
    obs, actions = th.as_tensor(buffer.observations[rows, 0]).float(), th.as_tensor(buffer.actions[rows, 0])
    want = th.as_tensor(buffer.rewards[rows, 0]).float()
    want[:3] = model.labeller.label(obs[:3], actions[:3])[:, 0].float()
    th.testing.assert_close(model.critic_rewards(rows), want)
    model.rnd_coef = 0.1
    model.save(tmp_path / "optimistic.zip")
    loaded = SPAARS.load(tmp_path / "optimistic.zip", env=gym.make("hopper-medium"), offline_data=dataset)
    for name, tensor in model.labeller.state_dict().items():
        assert th.equal(tensor, loaded.labeller.state_dict()[name]), name
    assert loaded.labeller.reward_optimizer.state_dict()["state"]  # its Adam moments came back too
    with pytest.raises(ValueError, match="trained with offline_reward='optimistic'; loading cannot make it 'dataset'"):
        SPAARS.load(tmp_path / "optimistic.zip", env=gym.make("hopper-medium"), offline_reward="dataset")
    again = SPAARS.load(tmp_path / "optimistic.zip", env=gym.make("hopper-medium"), offline_reward="optimistic")
    assert again.labeller is not None  # repeating the saved setting is fine (its offline_ratio is the saved one)
    with pytest.raises(ValueError, match="set offline_ratio"):
        hopper_spaars(offline_data=dataset, offline_reward="optimistic")
    with pytest.raises(ValueError, match=r"fill the buffer \(buffer_size 3000\).*raise buffer_size"):
        hopper_spaars(offline_data=dataset, offline_ratio=0.5, buffer_size=3000)
    with pytest.raises(ValueError, match="give offline_data"):
        hopper_spaars(offline_ratio=0.5, offline_reward="optimistic")
    with pytest.raises(ValueError, match="Unknown offline_reward 'supe'"):
        hopper_spaars(offline_reward="supe")


def test_bc_fit_std_false_is_the_papers_bc_on_the_mean_alone():
    changed = {}
    for fit in (True, False):
        model = hopper_spaars(bc_fit_std=fit, max_phase1_steps=10**6)
        before = model.policy.actor.log_std.weight.detach().clone()
        model.learn(150)
        changed[fit] = not th.equal(before, model.policy.actor.log_std.weight.detach())
    assert changed == {True: True, False: False}


def test_raw_critic_input_blend_scores_pi_raw_at_the_executed_blend():
    from sb3_spaars.spaars.equations import raw_actor_critic_input

    a_raw = th.full((4, 3), 0.8, requires_grad=True)
    a_z = th.full((4, 3), -0.4, requires_grad=True)
    assert raw_actor_critic_input(a_raw, a_z, 0.25, "raw") is a_raw
    blended = raw_actor_critic_input(a_raw, a_z, 0.25, "blend")
    th.testing.assert_close(blended, th.full((4, 3), 0.75 * -0.4 + 0.25 * 0.8))
    blended.sum().backward()
    th.testing.assert_close(a_raw.grad, th.full((4, 3), 0.25))  # pi_raw's share of the action
    assert a_z.grad is None  # Dec(pi_z(s), s) is held fixed
    # In a real Phase-2 ramp it changes pi_raw's training and nothing else before it.
    actors = {}
    for where in ("raw", "blend"):
        model = hopper_spaars(raw_critic_input=where, max_phase1_steps=100, alpha_steps=10**6)
        model.learn(200)
        assert model.phase == 2 and 0 < model.alpha < 1
        actors[where] = th.cat([p.detach().flatten() for p in model.policy.actor.parameters()])
    assert not th.equal(actors["raw"], actors["blend"])
    with pytest.raises(ValueError, match="Unknown raw_critic_input 'mix'"):
        hopper_spaars(raw_critic_input="mix")


def test_monte_carlo_returns_restart_at_each_episode_end():
    from sb3_spaars.common.offline_buffer import monte_carlo_returns

    returns = monte_carlo_returns(np.array([1.0, 2.0, 3.0, 4.0, 5.0]), np.array([False, True, False, False, False]), 0.5)
    np.testing.assert_allclose(returns, [1 + 0.5 * 2, 2, 3 + 0.5 * 4 + 0.25 * 5, 4 + 0.5 * 5, 5])  # the last row ends one


def test_critic_mc_floor_holds_dataset_targets_at_their_returns_and_leaves_online_rows_free(tmp_path):
    from sb3_spaars.common.ensemble import critic_regression_loss
    from sb3_spaars.data import OfflineDataset

    n, gamma = 3000, 0.99
    rng = np.random.default_rng(0)
    ends = np.arange(n) % 100 == 99  # 30 episodes of 100 steps, each ended by termination
    dataset = OfflineDataset(rng.normal(size=(n, 11)), rng.uniform(-1, 1, (n, 3)), np.full(n, 7.0), rng.normal(size=(n, 11)),
                             ends, np.zeros(n, dtype=bool))
    model = hopper_spaars(offline_data=dataset, critic_mc_floor=True, learning_starts=10, gamma=gamma)
    to_go = 100 - np.arange(n) % 100  # steps left in each row's episode
    np.testing.assert_allclose(model.mc_floor()[:n], 7.0 * (1 - gamma**to_go) / (1 - gamma), rtol=1e-5)
    assert np.isneginf(model.mc_floor()[n:]).all()
    model.learn(60)
    data, floor, _, _ = model.sample_batch(256)
    online = data.rewards.squeeze(-1) != 7.0
    assert online.any() and th.isneginf(floor[online]).all() and (floor[~online] >= 7.0).all()
    # The floor enters the critic's target: a floor above every soft target is the target.
    obs, actions, role = data.observations, data.actions, model.policy.role
    high = th.full((256,), 1e4)
    loss = model.critic_loss(obs, actions, data.rewards.squeeze(-1), 1.0 - data.dones.squeeze(-1), gamma, data.next_observations,
                             role, high)
    th.testing.assert_close(loss, critic_regression_loss(model.critic(obs, actions), high))
    # Not saved with the model (a million floats): rebuilt from the reloaded buffer.
    model.save(tmp_path / "m.zip")
    model.save_replay_buffer(tmp_path / "buffer.pkl")
    loaded = SPAARS.load(tmp_path / "m.zip", env=gym.make("hopper-medium"))
    loaded.load_replay_buffer(tmp_path / "buffer.pkl")
    assert loaded._mc_floor is None and loaded.critic_mc_floor
    np.testing.assert_array_equal(loaded.mc_floor(), model.mc_floor())
    with pytest.raises(ValueError, match="critic_mc_floor=True floors the targets of the dataset's transitions"):
        hopper_spaars(critic_mc_floor=True, learning_starts=10).learn(30)


def test_the_hand_over_fixes_leave_phase_1_bit_for_bit_as_it_was():
    """The guard, its ratchet and the accepted anchor act from Phase 2 on: with them on, Phase 1 trains the same weights
    from the same seed. So a run's first max_phase1_steps read as the Phase-1 fixes' alone (RESULTS.md's ablation table)."""
    phase1 = dict(latent_divergence="prior_kl", latent_target_kl=5.0, latent_kl_ramp="returns", latent_kl_window=2,
                  latent_kl_evidence="mode", latent_kl_rollback=True, learning_starts=0, max_phase1_steps=10**6)  # fmt: skip
    plain = hopper_spaars(**phase1).learn(700)  # each model seeds the global RNGs when built: build, then learn
    fixed = hopper_spaars(**phase1, handover_guard=True, handover_reference="accepted", raw_anchor_coef=0.4,
                          raw_anchor_target="accepted").learn(700)
    assert plain.phase == fixed.phase == 1 and plain.kl_trust_region.decisions >= 1
    for part in ("latent_actor", "actor", "critic", "rnd"):
        assert same_weights(weights(getattr(plain.policy, part)), weights(getattr(fixed.policy, part))), part
    assert fixed.policy.accepted_actor is not None and plain.policy.accepted_actor is None


def test_latent_awr_regresses_pi_z_onto_the_buffers_latents_by_their_advantage(tmp_path):
    """latent_actor_loss="awr": log_prob_and_mode gives the density sample() reports and the mode sample() plays; under Q = 20 a[0] for every member, the
    loss pulls pi_z's mode toward the latents of the batch actions with the larger a[0] (their advantage over the mode
    is positive, their weight at the cap) and away from the others; a short learn trains pi_z otherwise than SAC does,
    and the setting survives a save."""
    model = hopper_spaars(latent_actor_loss="awr")
    policy, actor = model.policy, model.policy.latent_actor
    th.manual_seed(3)
    with th.no_grad():
        for param in actor.trunk.parameters():
            param.normal_(0.0, 0.3)
    obs = observations(256, seed=4)
    z, log_prob = actor.sample(obs)
    prior_mean, prior_log_std = policy.skill_model.prior(obs)
    inside = (z.abs() < actor.bound - 1e-3).all(-1) & (((z - prior_mean) / (actor.spread * prior_log_std.exp())).abs() < 0.99).all(-1)
    assert inside.float().mean() > 0.5
    log_prob_at, mode = actor.log_prob_and_mode(obs, z)
    th.testing.assert_close(log_prob_at[inside], log_prob[inside].detach(), rtol=1e-4, atol=1e-4)
    th.testing.assert_close(mode, actor.sample(obs, deterministic=True)[0])

    model = hopper_spaars(latent_actor_loss="awr")  # pi_z at the prior again
    policy, actor = model.policy, model.policy.latent_actor
    model.policy.critic = model.critic = linear_ensemble([20.0, 20.0], [0.0, 0.0])
    obs = observations(128, seed=6)
    up, down = th.zeros(64, 3), th.zeros(64, 3)
    up[:, 0], down[:, 0] = 0.9, -0.9
    actions, states = th.cat([up, down]), th.cat([obs[:64], obs[:64]])
    with th.no_grad():
        z_up, z_down = policy.action_embedding(obs[:64], up), policy.action_embedding(obs[:64], down)

    def distances():
        with th.no_grad():
            mode = actor.sample(obs[:64], deterministic=True)[0]
        return float((mode - z_up).norm(dim=-1).mean()), float((mode - z_down).norm(dim=-1).mean())

    before = distances()
    for _ in range(300):
        z, log_prob_z, a_z = policy.latent_action(states)
        loss = model.latent_loss(states, actions, None, None, None, th.tensor(1.0), log_prob_z, z)
        actor.optimizer.zero_grad()
        loss.backward()
        actor.optimizer.step()
    after = distances()
    assert before[0] > before[1] and after[0] < after[1]  # from nearer the down latents to nearer the up latents
    assert after[0] < 0.7 * before[0]

    trained = {}
    for kind in ("sac", "awr"):
        run = hopper_spaars(latent_actor_loss=kind)
        run.learn(200)
        trained[kind] = weights(run.policy.latent_actor)
    assert not same_weights(trained["sac"], trained["awr"])
    run.save(tmp_path / "awr.zip")
    assert SPAARS.load(tmp_path / "awr.zip").latent_actor_loss == "awr"
    with pytest.raises(ValueError, match="Unknown latent_actor_loss 'ppo'"):
        hopper_spaars(latent_actor_loss="ppo")
