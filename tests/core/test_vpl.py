"""VPL's latent-conditional reward model (curripo_core/vpl.py): it tells two groups of users apart from their
labels alone, places a user it never trained on inside its own group, resumes a killed fit exactly, and its file
round-trips."""

import math

import numpy as np
import pytest
import torch

from curripo_core.data import Preferences, Segments
from curripo_core.vpl import (
    VPLConfig,
    _pool_tensor,
    fit_vpl,
    infer_latents,
    latent_reward,
    load_vpl,
    save_vpl,
)

M, L = 400, 5


@pytest.fixture(scope="module")
def pool():
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(M, L, 3)).astype(np.float32)
    act = rng.uniform(-1, 1, (M, L, 1)).astype(np.float32)
    return Segments(obs=obs, act=act, features=obs[..., :1].copy())


def group_return(pool, group):
    """Two latent groups: one wants obs[0] high, the other low (read from states, never told to the model)."""
    x = pool.obs[..., 0].sum(1)
    return x if group == 0 else -x


def labelled(pool, groups, pairs, seed):
    rng = np.random.default_rng(seed)
    i0 = rng.integers(0, M, (len(groups), pairs))
    i1 = (i0 + rng.integers(1, M, (len(groups), pairs))) % M
    y = np.stack(
        [(group_return(pool, g)[b] > group_return(pool, g)[a]).astype(np.float32) for g, a, b in zip(groups, i0, i1)]
    )
    return Preferences(i0, i1, y, y.copy())


GROUPS = [0] * 6 + [1] * 6
SMALL = VPLConfig(hidden=64, steps=2000, save_every=500)


@pytest.fixture(scope="module")
def two_groups(pool):
    prefs = labelled(pool, GROUPS, 300, seed=1)
    return prefs, fit_vpl(pool, prefs, SMALL, seed=0)


def test_vpl_learns_both_groups_and_places_an_unseen_user_in_its_own_group(pool, two_groups):
    _, fit = two_groups
    assert fit.accuracy.min() >= 0.85 and fit.accuracy.mean() >= 0.9, fit.accuracy
    z = fit.latents
    centre = {0: z[:6].mean(0), 1: z[6:].mean(0)}
    spread = {g: np.linalg.norm(z[6 * g : 6 * g + 6] - centre[g], axis=1).max() for g in (0, 1)}
    assert np.linalg.norm(centre[0] - centre[1]) > 4 * max(spread.values())  # the groups are apart
    new = labelled(pool, [0, 1], 300, seed=2)  # one new user per group, its own pairs
    px = _pool_tensor(fit.model, pool)
    for k, g in enumerate((0, 1)):
        zk = infer_latents(fit.model, px, new.idx0[k], new.idx1[k], new.y[k], seed=5)
        own, other = np.linalg.norm(zk - centre[g]), np.linalg.norm(zk - centre[1 - g])
        assert own <= 3 * spread[g], (g, own, spread[g])
        assert other > 4 * own, (g, own, other)


def test_vpl_reward_of_a_user_is_zscored_over_the_pool_and_orders_its_groups_segments(pool, two_groups):
    _, fit = two_groups
    for u in (0, 6):
        r = latent_reward(fit.model, fit.latents[u], fit.mu[u], fit.sigma[u])
        steps = r(pool.obs.reshape(-1, 3), pool.act.reshape(-1, 1), pool.features.reshape(-1, 1))
        assert abs(steps.mean()) < 1e-4 and abs(steps.std() - 1) < 1e-4
        seg = steps.reshape(M, L).sum(1)
        rho = np.corrcoef(np.argsort(np.argsort(seg)), np.argsort(np.argsort(group_return(pool, GROUPS[u]))))[0, 1]
        assert rho > 0.8, (u, rho)


def test_vpl_file_round_trips_latents_statistics_and_rewards(pool, two_groups, tmp_path):
    _, fit = two_groups
    save_vpl(tmp_path / "vpl.safetensors", fit, {"users": 12})
    back, meta = load_vpl(tmp_path / "vpl.safetensors")
    assert meta["users"] == 12 and back.steps == fit.steps and back.model.cfg == fit.model.cfg
    for name in ("latents", "mu", "sigma", "accuracy"):
        np.testing.assert_array_equal(getattr(back, name), getattr(fit, name))
    obs, act = pool.obs[:3].reshape(-1, 3), pool.act[:3].reshape(-1, 1)
    a = latent_reward(fit.model, fit.latents[2], fit.mu[2], fit.sigma[2])(obs, act, None)
    b = latent_reward(back.model, back.latents[2], back.mu[2], back.sigma[2])(obs, act, None)
    np.testing.assert_array_equal(a, b)


class Killed(Exception):
    pass


def test_vpl_fit_killed_after_a_saved_state_resumes_to_the_uninterrupted_result(pool, tmp_path):
    prefs = labelled(pool, [0, 1, 0], 60, seed=3)
    cfg = VPLConfig(hidden=16, latent=4, steps=30, save_every=10)
    straight = fit_vpl(pool, prefs, cfg, seed=4)
    state = tmp_path / "fit.pt"

    def kill(step, total, loss):
        if step == 20:
            raise Killed

    with pytest.raises(Killed):
        fit_vpl(pool, prefs, cfg, seed=4, state_path=state, progress=kill)
    assert torch.load(state, weights_only=True)["step"] == 20
    resumed = fit_vpl(pool, prefs, cfg, seed=4, state_path=state)
    assert not state.exists()  # a finished fit leaves no state behind
    for (k, a), b in zip(straight.model.state_dict().items(), resumed.model.state_dict().values()):
        assert torch.equal(a, b), k
    np.testing.assert_array_equal(straight.latents, resumed.latents)


def test_vpl_kl_weight_is_a_cyclic_cosine_from_zero_to_its_weight():
    cfg = VPLConfig(steps=400, kl_cycles=4, kl_weight=2.0)
    assert cfg.kl_at(0) == 0.0 and cfg.kl_at(100) == 0.0 and cfg.kl_at(350) == cfg.kl_at(50)
    assert math.isclose(cfg.kl_at(50), 1.0) and 1.99 < cfg.kl_at(99) <= 2.0


@pytest.mark.parametrize(
    "field, value",
    [("latent", 0), ("context", 2_000_000), ("steps", 1.5), ("lr", 0.0), ("lr", float("nan")), ("kl_weight", -1.0),
     ("held_out", 1.0), ("batch_contexts", True)],
)  # fmt: skip
def test_vpl_config_out_of_bounds_is_refused(field, value):
    with pytest.raises(ValueError, match=f"VPLConfig.{field}"):
        VPLConfig(**{field: value})


def test_vpl_refuses_users_with_fewer_labelled_pairs_than_one_context(pool):
    prefs = labelled(pool, [0, 1], 40, seed=6)
    prefs.y[1, 3:] = np.nan  # user 1 skipped almost everything
    with pytest.raises(ValueError, match="user 1 has"):
        fit_vpl(pool, prefs, VPLConfig(hidden=8, steps=1), seed=0)


def test_loading_a_file_that_is_not_a_vpl_model_is_refused(tmp_path):
    from safetensors.numpy import save_file

    save_file(
        {"x": np.zeros(2, np.float32)}, str(tmp_path / "other.safetensors"), metadata={"format": "curripo.policy"}
    )
    with pytest.raises(ValueError, match="not a VPL model"):
        load_vpl(tmp_path / "other.safetensors")


def test_vpl_samples_its_latent_so_the_posteriors_spread_learns_from_the_labels(pool):
    """At step 0 the KL's weight is 0, so only a reparameterised sample z = mean + std * eps makes the BCE
    depend on the log-variance: one step must move its head (with z = mean it would not move)."""
    from curripo_core.vpl import VPLModel

    cfg = VPLConfig(hidden=16, latent=4, steps=1)
    fit = fit_vpl(pool, labelled(pool, [0, 1], 40, seed=8), cfg, seed=3)
    fresh = VPLModel(3, 1, L, cfg, seed=3)
    assert cfg.kl_at(0) == 0.0
    assert not torch.equal(fit.model.logvar_head.weight, fresh.logvar_head.weight)
