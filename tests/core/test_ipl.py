"""IPL (curripo_core/ipl.py) and the pool's transitions it learns from: the replay of the pool is exact, the
implicit reward Q - gamma V recovers a known reward's order on a small chain for users of opposite tastes and
their actors move their way, the pool's actions at +-1 give finite losses, a killed fit resumes exactly, the
networks' file round-trips."""

import math

import numpy as np
import pytest
import torch

from curripo_core.batched_mlp import MeanPolicy
from curripo_core.data import Preferences, Segments
from curripo_core.ipl import IPLConfig, expectile_loss, fit_ipl, load_ipl, save_ipl, segment_rewards

M, L = 300, 5


@pytest.fixture(scope="module")
def chain():
    """A 1-D chain: x' = clip(x + 0.2 a); random starts and actions, a fifth of them exactly at +-1."""
    rng = np.random.default_rng(0)
    act = rng.uniform(-1, 1, (M, L, 1)).astype(np.float32)
    act[: M // 5] = np.sign(act[: M // 5])
    xs = np.zeros((M, L + 1))
    xs[:, 0] = rng.uniform(-1, 1, M)
    for t in range(L):
        xs[:, t + 1] = np.clip(xs[:, t] + 0.2 * act[:, t, 0], -1.5, 1.5)
    obs, nxt = xs[:, :L, None].astype(np.float32), xs[:, 1:, None].astype(np.float32)
    return Segments(obs=obs, act=act, features=obs.copy()), nxt, np.zeros((M, L), bool)


def labelled(nxt, signs, pairs, seed):
    """User k's return is sign_k * sum_t x_{t+1}: one wants to go up the chain, the other down."""
    rng = np.random.default_rng(seed)
    i0 = rng.integers(0, M, (len(signs), pairs))
    i1 = (i0 + rng.integers(1, M, (len(signs), pairs))) % M
    ret = [sg * nxt[..., 0].sum(1) for sg in signs]
    y = np.stack([(ret[k][b] > ret[k][a]).astype(np.float32) for k, (a, b) in enumerate(zip(i0, i1))])
    return Preferences(i0, i1, y, y.copy())


def tensors(chain, cfg):
    pool, nxt, term = chain
    disc = torch.from_numpy((cfg.gamma * (1 - term)).astype(np.float32))
    return torch.from_numpy(pool.obs), torch.from_numpy(pool.act), torch.from_numpy(nxt), disc


@pytest.mark.slow  # a learning run, ~20-40 s (the terminal step and the expectile stay fast)
def test_ipl_implicit_reward_recovers_a_known_rewards_order_and_the_actors_move_their_way(chain):
    pool, nxt, term = chain
    cfg = IPLConfig(hidden=64, steps=800, save_every=100)
    losses = []
    fit = fit_ipl(
        pool, nxt, term, labelled(nxt, [1, -1], 300, 1), cfg, seed=0, progress=lambda k, n, ls: losses.append(ls)
    )
    assert all(math.isfinite(v) for ls in losses for v in ls.values())  # actions at +-1 included
    assert fit.accuracy.min() >= 0.85, fit.accuracy
    ret = nxt[..., 0].sum(1)
    for u, sign in ((0, 1), (1, -1)):
        r = segment_rewards(fit.nets, cfg, *tensors(chain, cfg), u, np.arange(M))
        rho = np.corrcoef(np.argsort(np.argsort(r)), np.argsort(np.argsort(sign * ret)))[0, 1]
        assert rho > 0.9, (u, rho)
        assert sign * MeanPolicy(fit.nets.actor, u).act(pool.obs.reshape(-1, 1)).mean() > 0.15


def test_a_terminal_step_has_no_bootstrap_in_its_implicit_reward(chain):
    """r = Q(s, a) - gamma (1 - done) V(s'): a fall removes exactly gamma V(s') (clipped) from the step."""
    pool, nxt, term = chain
    cfg = IPLConfig(hidden=16, steps=3)
    fit = fit_ipl(pool, nxt, term, labelled(nxt, [1, -1], 30, 7), cfg, seed=0)
    obs, act, no, disc = tensors(chain, cfg)
    fallen = disc.clone()
    fallen[0, :] = 0.0  # every step of segment 0 ends an episode
    seg = np.array([0])
    alive = segment_rewards(fit.nets, cfg, obs, act, no, disc, 1, seg)
    dead = segment_rewards(fit.nets, cfg, obs, act, no, fallen, 1, seg)
    lim = 1.0 / (cfg.chi2 * (1 - cfg.gamma))
    with torch.no_grad():
        v_next = fit.nets.v(no[0][None], rows=slice(1, 2)).squeeze(-1).clamp(-lim, lim)
    assert dead - alive == pytest.approx(float(cfg.gamma * v_next.sum()), rel=1e-4, abs=1e-5)


def test_expectile_loss_weighs_underestimates_by_the_expectile():
    v, target = torch.tensor([0.0, 0.0]), torch.tensor([2.0, -2.0])
    assert expectile_loss(v, target, 0.7).tolist() == pytest.approx([0.7 * 4, 0.3 * 4])


class Killed(Exception):
    pass


def test_ipl_fit_killed_after_a_saved_state_resumes_to_the_uninterrupted_result(chain, tmp_path):
    pool, nxt, term = chain
    prefs = labelled(nxt, [1, -1, 1], 40, 3)
    cfg = IPLConfig(hidden=16, steps=30, save_every=10)
    straight = fit_ipl(pool, nxt, term, prefs, cfg, seed=4)

    def kill(step, total, losses):
        if step == 20:
            raise Killed

    state = tmp_path / "fit.pt"
    with pytest.raises(Killed):
        fit_ipl(pool, nxt, term, prefs, cfg, seed=4, state_path=state, progress=kill)
    assert torch.load(state, weights_only=True)["step"] == 20  # it resumes from a saved state, not from scratch
    resumed = fit_ipl(pool, nxt, term, prefs, cfg, seed=4, state_path=state)
    assert not state.exists()
    for (k, a), b in zip(straight.nets.state_dict().items(), resumed.nets.state_dict().values()):
        assert torch.equal(a, b), k


def test_ipl_file_round_trips_every_users_networks(chain, tmp_path):
    pool, nxt, term = chain
    cfg = IPLConfig(hidden=16, steps=5)
    fit = fit_ipl(pool, nxt, term, labelled(nxt, [1, -1], 30, 5), cfg, seed=0)
    save_ipl(tmp_path / "ipl.safetensors", fit, cfg, {"users": 2})
    back, cfg_back, meta = load_ipl(tmp_path / "ipl.safetensors")
    assert cfg_back == cfg and meta["users"] == 2
    for (k, a), b in zip(fit.nets.state_dict().items(), back.nets.state_dict().values()):
        assert torch.equal(a, b), k
    o = pool.obs[:3].reshape(-1, 1)
    np.testing.assert_array_equal(MeanPolicy(back.nets.actor, 1).act(o), MeanPolicy(fit.nets.actor, 1).act(o))


@pytest.mark.parametrize(
    "field, value",
    [("steps", 0), ("pairs", 1.0), ("gamma", 1.0), ("expectile", 0.0), ("beta", float("nan")), ("chi2", -1.0),
     ("action_eps", 0.5), ("replay", False)],
)  # fmt: skip
def test_ipl_config_out_of_bounds_is_refused(field, value):
    with pytest.raises(ValueError, match=f"IPLConfig.{field}"):
        IPLConfig(**{field: value})


def test_ipl_refuses_transitions_of_another_shape_and_users_without_labels(chain):
    pool, nxt, term = chain
    prefs = labelled(nxt, [1, -1], 20, 6)
    with pytest.raises(ValueError, match="do not match"):
        fit_ipl(pool, nxt[:, :-1], term, prefs, IPLConfig(hidden=8, steps=1), seed=0)
    prefs.y[0] = np.nan
    with pytest.raises(ValueError, match="user 0 has none"):
        fit_ipl(pool, nxt, term, prefs, IPLConfig(hidden=8, steps=1), seed=0)


@pytest.mark.parametrize("task", ["hc-1d", "h-1d"])
def test_pool_replay_gives_the_stored_observations_and_their_successors(task, tmp_path):
    """The tiny pools of real MuJoCo: s_{t+1} of the replay is the stored s_{t+1} (bit for bit), and a Hopper
    fall is the segment's last step; a segment whose actions were changed no longer replays (refused)."""
    from curripo_core.pool import build_pool, replay_transitions
    from curripo_core.tasks import get_task

    t = get_task(task)
    seg = build_pool(t, "tiny", tmp_path).segments
    nxt, term = replay_transitions(t, seg)
    np.testing.assert_array_equal(nxt[:, :-1], seg.obs[:, 1:])
    assert not term[:, :-1].any()
    bad = Segments(obs=seg.obs, act=-seg.act, features=seg.features, start=seg.start)
    with pytest.raises(ValueError, match="do not replay"):
        replay_transitions(t, bad)


def test_a_users_ipl_fit_draws_the_same_whoever_shares_its_batch(chain):
    """Each user's draws come from its own generator (seed, user, step), not its row's or the batch's: user 1
    fitted beside user 0 (row 1), before it (row 0), beside user 2 or with user 0's labels changed ends with
    the same networks bit for bit; alone (a batch of one: the output layers' matrix-vector kernel rounds
    differently) to float precision. ``users`` picks and orders the rows; a bad list of users is refused."""
    pool, nxt, term = chain
    cfg = IPLConfig(hidden=16, steps=12)
    prefs = labelled(nxt, [1, -1, 1], 30, 7)
    flipped = Preferences(prefs.idx0, prefs.idx1, prefs.y.copy(), prefs.y_oracle)
    flipped.y[0] = 1 - flipped.y[0]
    fits = {
        (0, 1): fit_ipl(pool, nxt, term, prefs, cfg, seed=2, users=[0, 1]),
        (1, 0): fit_ipl(pool, nxt, term, prefs, cfg, seed=2, users=[1, 0]),
        (2, 1): fit_ipl(pool, nxt, term, prefs, cfg, seed=2, users=[2, 1]),
        "flipped": fit_ipl(pool, nxt, term, flipped, cfg, seed=2, users=[0, 1]),
    }
    alone = fit_ipl(pool, nxt, term, prefs, cfg, seed=2, users=[1])

    def user1(fit, row: int) -> dict:  # user 1's rows of every network (q's twins at row and n + row)
        n = fit.nets.n
        out = {}
        for k, x in fit.nets.state_dict().items():
            if x.dim() and x.shape[0] == 2 * n:
                out[k] = torch.cat([x[row : row + 1], x[n + row : n + row + 1]])
            elif x.dim() and x.shape[0] == n and not k.endswith(("in_mean", "in_std")):
                out[k] = x[row : row + 1]
        return out

    want = user1(fits[(0, 1)], 1)
    for key, row in (((1, 0), 0), ((2, 1), 1), ("flipped", 1)):
        got = user1(fits[key], row)
        assert all(torch.equal(want[k], got[k]) for k in want), key
        assert fits[key].accuracy[row] == fits[(0, 1)].accuracy[1]
    got = user1(alone, 0)
    assert all(torch.allclose(want[k], got[k], atol=1e-5) for k in want) and alone.nets.n == 1
    for bad in ([], [0, 0], [3]):
        with pytest.raises(ValueError, match="distinct rows"):
            fit_ipl(pool, nxt, term, prefs, cfg, seed=2, users=bad)
