"""Pool -> users -> labels -> bank -> PPO on a user's z-scored reward model, on real MuJoCo."""

import numpy as np
import pytest

from curripo_core.config import BankConfig, PPOConfig
from curripo_core.metrics import evaluate_policy, welfare
from curripo_core.pipeline import population_for
from curripo_core.pool import build_pool
from curripo_core.ppo import train_ppo
from curripo_core.reward_bank import compute_stats, fit_bank, user_reward
from curripo_core.users import make_preferences


@pytest.fixture(scope="module")
def setting(tmp_path_factory):
    pool = build_pool("hc-1d", "tiny", tmp_path_factory.mktemp("data"))
    pop = population_for(pool, 3, seed=0)
    prefs = make_preferences(pop, pool.segments, 400, "oracle", 0)
    cfg = BankConfig(max_steps=300, eval_every=100)
    fit = fit_bank(pool.segments, prefs, cfg, 0)
    return pool, pop, fit, compute_stats(fit.bank, pool.segments)


def test_user_reward_is_standardised_over_the_pool(setting):
    pool, pop, fit, stats = setting
    seg = pool.segments
    r = user_reward(fit.bank, stats, 1)
    obs, act = seg.obs.reshape(-1, seg.obs.shape[-1]), seg.act.reshape(-1, seg.act.shape[-1])
    z = r(obs, act, None)
    assert z.shape == (obs.shape[0],)
    assert abs(z.mean()) < 1e-3 and abs(z.std() - 1) < 1e-3
    with pytest.raises(ValueError, match="not in this bank"):
        user_reward(fit.bank, stats, 3)


def test_ppo_on_a_reward_model_and_ground_truth_evaluation(setting):
    pool, pop, fit, stats = setting
    cfg = PPOConfig(n_steps=64)
    res = train_ppo(pool.task, user_reward(fit.bank, stats, 0), 3 * cfg.batch_size, cfg, seed=0)
    assert len(res.logs) == 3 and np.isfinite(res.logs[-1]["mean_reward"])
    G, se, info = evaluate_policy(pool.task, res.policy, pop, episodes=3, horizon=200, seed=0)
    assert G.shape == (3,) and np.all((0 <= G) & (G <= 1)) and np.all(se >= 0)
    assert set(welfare(G)) == {"W_util", "W_nash", "W_egal"}
    assert info["alive_fraction"] == 1.0  # HalfCheetah never terminates


# ---------------------------------------------------------------------- the traversal on real MuJoCo + PPO
def _traversal(setting, out_dir=None, callback=None):
    from curripo_core.policy import make_pi0
    from curripo_core.traversal import Traversal, TraversalConfig, ppo_stage, probe_competence

    pool, pop, fit, stats = setting
    ppo_cfg = PPOConfig(n_steps=64)
    cfg = TraversalConfig(c_lo=0.0, stage_steps=512, budget_steps=1536, probe_episodes=2, probe_steps=100)
    pi0 = make_pi0(fit.bank.obs_dim, fit.bank.act_dim, ppo_cfg, seed=0)
    return Traversal(
        cfg,
        pop.n_users,
        pi0,
        ppo_stage(pool.task, fit.bank, stats, ppo_cfg, cfg, seed=0),
        probe_competence(pool.task, fit.bank, stats, cfg, 0, pool.segments.length),
        out_dir=out_dir,
        callback=callback,
    )


def test_real_traversal_resumes_after_a_kill_with_the_same_result(setting, tmp_path):
    from curripo_core.traversal import wake_is_tree

    full = _traversal(setting).run()
    assert full.state.stop_reason == "budget" and len(full.wake) == 4 and wake_is_tree(full.wake)
    comp = full.state.comp_array
    assert comp.shape == (4, 3) and np.all((comp >= 0) & (comp <= 1))
    assert all(n.kl_ref is not None and n.kl_ref >= 0 for n in full.wake[1:])

    class Killed(Exception):
        pass

    def kill(ev):
        if ev["event"] == "stage_start" and ev["stage"] == 2:
            raise Killed

    with pytest.raises(Killed):
        _traversal(setting, tmp_path, kill).run()
    resumed = _traversal(setting, tmp_path).run()
    assert [(n.parent, n.user) for n in resumed.wake] == [(n.parent, n.user) for n in full.wake]
    assert np.allclose(resumed.state.comp_array, comp)
    obs = np.random.default_rng(0).standard_normal((5, fit_obs_dim(setting)))
    for a, b in zip(resumed.policies, full.policies):
        assert np.array_equal(a.act(obs, deterministic=True), b.act(obs, deterministic=True))


def fit_obs_dim(setting):
    return setting[2].bank.obs_dim


def test_probe_counts_segments_after_a_fall_as_zero():
    from curripo_core.policy import ActorCritic
    from curripo_core.tasks import get_task
    from curripo_core.traversal import probe_segments

    task = get_task("h-1d")
    pol = ActorCritic(11, 3, 64, seed=0, init_log_std=0.5)  # a random policy: Hopper falls within 1000 steps
    obs, act, alive = probe_segments(task, pol, episodes=2, steps=1000, seed=0, segment_len=5)
    assert obs.shape == (400, 5, 11) and act.shape == (400, 5, 3)
    assert alive[0] and not alive.all()
    # per episode: alive segments form a prefix (once fallen, never alive again)
    for ep in alive.reshape(2, 200):
        k = int(ep.sum())
        assert ep[:k].all() and not ep[k:].any()


@pytest.mark.slow  # two real traversals (~30 s each on 2 cores); test_traversal pins the race's invariant fast
@pytest.mark.parametrize("start_rule", ["best", "race"])
def test_stored_probes_read_again_give_the_traversals_own_comp_table(setting, tmp_path, start_rule):
    """Onboarding's premise: the wake re-read from its stored probe segments, with no rollout, is exactly the
    comp table the traversal wrote, a race's row included (the kept racer's segments are the ones stored)."""
    from curripo_core.probes import stored_indices, wake_competence
    from curripo_core.traversal import TraversalConfig, build_traversal

    pool, pop, fit, stats = setting
    cfg = TraversalConfig(
        c_lo=0.0,
        c_stop=1.0,
        stage_steps=512,
        budget_steps=3072,
        probe_episodes=2,
        probe_steps=100,
        start_rule=start_rule,
    )
    core = build_traversal(
        pool.task, fit.bank, stats, cfg, PPOConfig(n_steps=64), 0, pool.segments.length, tmp_path, store_probes=True
    )
    res = core.run()
    assert stored_indices(tmp_path) == [n.index for n in res.wake]
    again, _ = wake_competence(fit.bank, stats, tmp_path, stored_indices(tmp_path))
    assert again.shape == res.state.comp_array.shape
    assert np.array_equal(again, res.state.comp_array)
    # whether a stage races (its user best served by a checkpoint other than pi_0) is this world's, and on this
    # machine's fit none does (the fit differs in its last bits between machines: docs/results.md); every race's
    # row is then checked by the equality above, and test_traversal's trap world pins the race invariant itself
    raced = [n.index for n in res.wake[1:] if "race" in n.info]
    assert start_rule == "race" or not raced


def test_store_probes_needs_a_directory(setting):
    from curripo_core.traversal import TraversalConfig, build_traversal

    pool, _, fit, stats = setting
    with pytest.raises(ValueError, match="needs an out_dir"):
        build_traversal(pool.task, fit.bank, stats, TraversalConfig(), PPOConfig(), 0, 25, store_probes=True)


def test_a_continued_wake_rereads_its_stored_probes_with_the_current_models_and_grows_on_real_mujoco(setting, tmp_path):
    """A traversal over users 0 and 1, continued over users 2, 0 and 1 (a newcomer first): the inherited
    checkpoints' rows are read again from the stored probes, so the old users' columns are exactly the
    parent's table and the newcomer's is its own model's reading; the continuation's stages add probes."""
    from curripo_core.probes import stored_indices, wake_competence
    from curripo_core.reward_bank import assemble_bank, save_bank
    from curripo_core.traversal import Grow, TraversalConfig, build_traversal

    pool, pop, fit, stats = setting
    save_bank(tmp_path / "bank.safetensors", fit.bank, stats)
    members = lambda users: assemble_bank([(tmp_path / "bank.safetensors", u) for u in users])  # noqa: E731
    cfg = TraversalConfig(c_lo=0.0, c_stop=1.0, stage_steps=512, budget_steps=512, probe_episodes=2, probe_steps=100)
    ppo = PPOConfig(n_steps=64)
    L = pool.segments.length
    old_bank, old_stats = members([0, 1])
    parent = build_traversal(
        pool.task, old_bank, old_stats, cfg, ppo, 0, L, tmp_path / "parent", store_probes=True
    ).run()
    assert parent.state.stop_reason == "budget" and len(parent.wake) == 2
    bank, st = members([2, 0, 1])
    grow = Grow(tmp_path / "parent", parent_users=(0, 1), users=(2, 0, 1))
    core = build_traversal(pool.task, bank, st, cfg, ppo, 1, L, tmp_path / "grown", store_probes=True, grow=grow)
    comp = core.state.comp_array
    assert comp.shape == (2, 3) and core.state.inherited == 2 and core.state.steps_used == 0
    assert np.array_equal(comp[:, 1:], parent.state.comp_array)  # the same models, the same stored segments
    alone = wake_competence(*members([2]), tmp_path / "parent", [0, 1])[0]
    assert np.array_equal(comp[:, :1], alone)
    assert core.state.wake[1].user == 1 + parent.wake[1].user  # user 0 is column 1 now, user 1 column 2
    res = core.run()
    assert len(res.wake) == 3 and res.wake[2].parent in (0, 1) and res.state.steps_used == res.wake[2].steps
    assert stored_indices(tmp_path / "grown") == [0, 1, 2]
    assert res.state.comp_array[:2].tolist() == comp.tolist()  # the inherited rows are not probed again
    with pytest.raises(ValueError, match="holds no traversal to continue"):
        build_traversal(pool.task, bank, st, cfg, ppo, 1, L, tmp_path / "other", grow=Grow(tmp_path, (0, 1), (2, 0, 1)))
    for w in (0, 1):
        (tmp_path / "grown" / "probes" / f"probe_{w:04d}.npz").unlink()
    with pytest.raises(ValueError, match=r"no stored probe segments of wake indices \[0, 1\]"):
        build_traversal(
            pool.task, bank, st, cfg, ppo, 1, L, tmp_path / "g2", grow=Grow(tmp_path / "grown", (2, 0, 1), (2, 0, 1))
        )


def test_probe_segments_keep_the_qpos_of_each_steps_state_through_their_stored_file(setting, tmp_path):
    """A gait a traversal produced can be replayed on screen (issue 19): every probe step's qpos is that of the
    state its observation shows (HalfCheetah observes qpos without the root's x), not of the next state, and the
    stored file gives back exactly what was rolled out; a file stored before qpos was kept loads without it."""
    from curripo_core.policy import make_pi0
    from curripo_core.probes import load_probe, probe_path, save_probe
    from curripo_core.traversal import probe_rollout

    pool, _, fit, _ = setting
    pi0 = make_pi0(fit.bank.obs_dim, fit.bank.act_dim, PPOConfig(), seed=0)
    seg, alive = probe_rollout(pool.task, pi0, 2, 100, seed=5, segment_len=25)
    nq = seg.qpos.shape[-1]
    assert seg.qpos.shape == (8, 25, nq) and alive.all()
    assert np.allclose(seg.obs[..., : nq - 1], seg.qpos[..., 1:], atol=1e-6)  # s_t's qpos, root x aside
    assert np.all(np.diff(seg.qpos[:, :, 0], axis=1) != 0)  # the root moves: a replay has something to show
    save_probe(tmp_path, 3, seg, alive)
    back, back_alive = load_probe(tmp_path, 3)
    assert np.array_equal(back.qpos, seg.qpos) and np.array_equal(back.obs, seg.obs)
    assert np.array_equal(back_alive, alive)
    np.savez(probe_path(tmp_path, 4), obs=seg.obs, act=seg.act, features=seg.features, alive=alive)  # an old file
    assert load_probe(tmp_path, 4)[0].qpos is None
