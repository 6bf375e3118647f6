"""CPL (curripo_core/cpl.py): its contrastive loss is the paper's formula, a step on a pair raises the preferred
segment's likelihood, users with opposite tastes get opposite actors, a killed fit resumes exactly in either
phase, and the actors' file round-trips."""

import math

import numpy as np
import pytest
import torch

from curripo_core.batched_mlp import MeanPolicy
from curripo_core.cpl import (
    CPLConfig,
    _actors,
    _pair_lp,
    behaviour_clone,
    cpl_loss,
    fit_cpl,
    load_cpl,
    log_likelihood,
    save_cpl,
)
from curripo_core.data import Preferences, Segments

M, L = 300, 5


@pytest.fixture(scope="module")
def pool():
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(M, L, 3)).astype(np.float32)
    act = rng.uniform(-1, 1, (M, L, 2)).astype(np.float32)
    act[:40] = np.sign(act[:40])  # as in the real pools, some actions exactly at +-1
    return Segments(obs=obs, act=act, features=obs[..., :1].copy())


def labelled(pool, signs, pairs, seed):
    """User k prefers the segment whose first action coordinate sums higher (sign +1) or lower (-1)."""
    rng = np.random.default_rng(seed)
    i0 = rng.integers(0, M, (len(signs), pairs))
    i1 = (i0 + rng.integers(1, M, (len(signs), pairs))) % M
    ret = [sg * pool.act[..., 0].sum(1) for sg in signs]
    y = np.stack([(ret[k][b] > ret[k][a]).astype(np.float32) for k, (a, b) in enumerate(zip(i0, i1))])
    return Preferences(i0, i1, y, y.copy())


def test_cpl_loss_is_the_biased_contrastive_formula_by_hand():
    lp0 = torch.tensor([[-1.0, -2.0], [-0.5, -0.5]])  # two pairs, two steps each
    lp1 = torch.tensor([[-0.2, -0.3], [-4.0, -1.0]])
    y = torch.tensor([1.0, 0.5])
    alpha, bias = 0.1, 0.5
    s0, s1 = [-0.3, -0.1], [-0.05, -0.5]

    def nls(x):  # -log sigmoid(x)
        return math.log1p(math.exp(-x))

    hand = (nls(s1[0] - bias * s0[0]) + 0.5 * nls(s1[1] - bias * s0[1]) + 0.5 * nls(s0[1] - bias * s1[1])) / 2
    assert float(cpl_loss(lp0, lp1, y, alpha, bias)) == pytest.approx(hand, rel=1e-6)


def test_a_step_on_one_pair_raises_the_preferred_segments_likelihood_over_the_other(pool):
    cfg = CPLConfig(hidden=16, dropout=0.0)
    actors = _actors(1, 3, 2, cfg, seed=1)
    a, b = np.array([[3]]), np.array([[7]])
    obs, act = torch.from_numpy(pool.obs), torch.from_numpy(pool.act)
    before0, before1 = (x.sum().item() for x in _pair_lp(actors, obs, act, a, b))
    opt = torch.optim.SGD(actors.parameters(), lr=0.05)
    lp0, lp1 = _pair_lp(actors, obs, act, a, b)
    cpl_loss(lp0, lp1, torch.tensor([[1.0]]), cfg.alpha, cfg.bias).sum().backward()  # segment b preferred
    opt.step()
    after0, after1 = (x.sum().item() for x in _pair_lp(actors, obs, act, a, b))
    assert after1 > before1  # the preferred segment is likelier
    assert after1 - after0 > before1 - before0


@pytest.mark.slow  # a learning run, ~25-45 s (the loss by hand and one step stay fast)
def test_users_with_opposite_tastes_get_opposite_actors_and_no_loss_is_nan_at_the_action_bounds(pool):
    prefs = labelled(pool, [1, -1], 300, seed=1)
    losses = []
    fit = fit_cpl(
        pool, prefs, CPLConfig(hidden=64, bc_steps=300, steps=1500, warmup=100, save_every=100), seed=0,
        progress=lambda phase, k, n, loss: losses.append(loss),
    )  # fmt: skip
    assert losses and all(math.isfinite(x) for x in losses)
    mean_a0 = [MeanPolicy(fit.actors, u).act(pool.obs.reshape(-1, 3))[:, 0].mean() for u in (0, 1)]
    assert mean_a0[0] > 0.2 and mean_a0[1] < -0.2, mean_a0
    assert fit.accuracy.mean() > 0.6, fit.accuracy
    mu = fit.actors(torch.from_numpy(pool.obs[:40].reshape(1, -1, 3)).expand(2, -1, -1))
    assert torch.isfinite(log_likelihood(mu, torch.from_numpy(pool.act[:40].reshape(1, -1, 2)))).all()


class Killed(Exception):
    pass


@pytest.mark.parametrize("phase, at", [("bc", 10), ("fine-tune", 20)])
def test_cpl_fit_killed_in_either_phase_resumes_to_the_uninterrupted_result(pool, tmp_path, phase, at):
    prefs = labelled(pool, [1, -1, 1], 50, seed=3)
    cfg = CPLConfig(hidden=16, bc_steps=20, steps=30, warmup=5, save_every=10)
    straight = fit_cpl(pool, prefs, cfg, seed=4)
    state = tmp_path / "fit.pt"

    def kill(ph, step, total, loss):
        if ph == phase and step == at:
            raise Killed

    with pytest.raises(Killed):
        fit_cpl(pool, prefs, cfg, seed=4, state_path=state, progress=kill)
    saved = torch.load(state, weights_only=True)
    assert (saved["phase"], saved["step"]) == ({"bc": "bc", "fine-tune": "ft"}[phase], at)
    resumed = fit_cpl(pool, prefs, cfg, seed=4, state_path=state)
    assert not state.exists()
    for (k, a), b in zip(straight.actors.state_dict().items(), resumed.actors.state_dict().values()):
        assert torch.equal(a, b), k
    np.testing.assert_array_equal(straight.accuracy, resumed.accuracy)


def test_cpl_file_round_trips_every_users_actions(pool, tmp_path):
    prefs = labelled(pool, [1, -1], 40, seed=5)
    fit = fit_cpl(pool, prefs, CPLConfig(hidden=16, bc_steps=5, steps=5, warmup=2), seed=0)
    cfg = CPLConfig(hidden=16, bc_steps=5, steps=5, warmup=2)
    save_cpl(tmp_path / "cpl.safetensors", fit, cfg, {"users": 2})
    back, cfg_back, meta = load_cpl(tmp_path / "cpl.safetensors")
    assert meta["users"] == 2 and cfg_back == cfg and back.actors.config() == fit.actors.config()
    np.testing.assert_array_equal(back.accuracy, fit.accuracy)
    o = pool.obs[:4].reshape(-1, 3)
    for u in (0, 1):
        np.testing.assert_array_equal(MeanPolicy(back.actors, u).act(o), MeanPolicy(fit.actors, u).act(o))


@pytest.mark.parametrize(
    "field, value",
    [("hidden", 0), ("steps", 2.0), ("dropout", 1.0), ("alpha", 0.0), ("bias", 1.5), ("lr", float("inf")),
     ("batch", True)],
)  # fmt: skip
def test_cpl_config_out_of_bounds_is_refused(field, value):
    with pytest.raises(ValueError, match=f"CPLConfig.{field}"):
        CPLConfig(**{field: value})


def test_cpl_refuses_a_user_without_labelled_pairs_and_a_file_of_another_kind(pool, tmp_path):
    prefs = labelled(pool, [1, -1], 20, seed=6)
    prefs.y[1] = np.nan
    with pytest.raises(ValueError, match="user 1 has none"):
        fit_cpl(pool, prefs, CPLConfig(hidden=8, bc_steps=1, steps=1), seed=0)
    with pytest.raises(ValueError, match="user 9 is not among"):
        MeanPolicy(_actors(2, 3, 2, CPLConfig(hidden=8), 0), 9)
    from safetensors.numpy import save_file

    save_file({"x": np.zeros(2, np.float32)}, str(tmp_path / "o.safetensors"), metadata={"format": "curripo.vpl"})
    with pytest.raises(ValueError, match="not a CPL actors file"):
        load_cpl(tmp_path / "o.safetensors")


def test_a_users_cpl_fine_tuning_draws_the_same_whoever_shares_its_batch(pool):
    """Each user's fine-tuning draws come from its own generator (seed, user, step), not its row's or the
    batch's: user 1 fine-tuned beside user 0 (row 1), before it (row 0), beside user 2, with user 0's labels
    changed, or alone ends with the same actor bit for bit; a clone made beforehand (``bc``) gives what the
    fit's own clone gives; ``users`` picks and orders the rows; a bad list is refused."""
    cfg = CPLConfig(hidden=16, bc_steps=6, steps=8, warmup=2)
    prefs = labelled(pool, [1, -1, 1], 40, seed=8)
    flipped = Preferences(prefs.idx0, prefs.idx1, prefs.y.copy(), prefs.y_oracle)
    flipped.y[0] = 1 - flipped.y[0]
    clone = behaviour_clone(pool, cfg, seed=1)
    fits = {
        (0, 1): (fit_cpl(pool, prefs, cfg, seed=1, users=[0, 1]), 1),
        (1, 0): (fit_cpl(pool, prefs, cfg, seed=1, users=[1, 0], bc=clone), 0),
        (2, 1): (fit_cpl(pool, prefs, cfg, seed=1, users=[2, 1], bc=clone), 1),
        "flipped": (fit_cpl(pool, flipped, cfg, seed=1, users=[0, 1], bc=clone), 1),
        "alone": (fit_cpl(pool, prefs, cfg, seed=1, users=[1], bc=clone), 0),
    }
    ref, r0 = fits[(0, 1)]
    for key, (fit, row) in fits.items():
        for (k, x), y in zip(ref.actors.state_dict().items(), fit.actors.state_dict().values()):
            if k.startswith(("weights", "biases")):
                assert torch.equal(x[r0], y[row]), (key, k)
        assert fit.accuracy[row] == ref.accuracy[r0], key
    for bad in ([], [1, 1], [-1]):
        with pytest.raises(ValueError, match="distinct rows"):
            fit_cpl(pool, prefs, cfg, seed=1, users=bad, bc=clone)


def test_a_saved_fit_is_read_back_only_under_its_own_config(pool, tmp_path):
    """fit_files.saved_fit, which a resumed CPL or IPL run reads a user's saved fit through: none where there is
    no file, the fit where its config is the run's, refused (naming both) where it is another's."""
    from curripo_core.fit_files import saved_fit

    cfg = CPLConfig(hidden=8, bc_steps=2, steps=2, warmup=1)
    path = tmp_path / "cpl_user_000.safetensors"
    assert saved_fit(path, load_cpl, cfg) is None
    save_cpl(path, fit_cpl(pool, labelled(pool, [1], 20, seed=9), cfg, seed=0), cfg)
    assert saved_fit(path, load_cpl, cfg).actors.config()["hidden"] == 8
    with pytest.raises(ValueError, match="was fitted with .*'steps': 2.*this run asks for .*'steps': 3"):
        saved_fit(path, load_cpl, CPLConfig(hidden=8, bc_steps=2, steps=3, warmup=1))
