"""PPO's batches: K runs in one loop are bit for bit the K runs trained alone (batches of one); no leaks
between runs; a killed and resumed batch is the unbroken one; a run stopped by target_kl is masked. Real
MuJoCo."""

import numpy as np
import pytest

from curripo_core.config import PPOConfig
from curripo_core.policy import ActorCritic
from curripo_core.ppo import PPO, STATE_FILE, target_speed_reward, train
from curripo_core.tasks import get_task

HC = get_task("hc-1d")
HOP = get_task("h-1d")
SMALL = PPOConfig(n_envs=4, n_steps=32)  # 128 transitions, 2 minibatches of 64 per epoch


def _strip(logs):
    """Per-rollout logs without wall-clock time."""
    return [{k: v for k, v in log.items() if k != "seconds"} for log in logs]


def _assert_same_rollout(ro, bro_run):
    for name in ("obs_raw", "obs", "actions", "applied", "logp", "values", "mu", "features", "trunc_values"):
        np.testing.assert_array_equal(getattr(ro, name), getattr(bro_run, name), err_msg=name)
    for name in ("rewards", "advantages", "returns"):
        np.testing.assert_array_equal(getattr(ro, name), getattr(bro_run, name), err_msg=name)


@pytest.mark.parametrize(
    "task, cfg",
    [
        (HC, SMALL),
        # KL anchor in the loss and a tight target_kl: early stops (masking) on the path
        (HC, PPOConfig(n_envs=4, n_steps=32, kl_beta=0.1, kl_mode="loss", target_kl=0.002)),
        # Hopper (terminations and resets), KL in the reward, RND
        (HOP, PPOConfig(n_envs=4, n_steps=32, kl_beta=0.1, rnd_coef=1.0)),
    ],
    ids=["plain", "kl-loss-early-stop", "hopper-logratio-rnd"],
)
def test_k3_each_run_equals_its_run_alone(task, cfg):
    """Run k of a batch of 3 (own seed, own reward) is its run alone (a batch of one): the first update, then every
    rollout's log and the final parameters of a short training, exactly. Bit-identity is stronger than
    a statistical check of mean velocity against the spread of separate runs: it says the batch is
    those separate runs."""
    seeds, targets = [3, 8, 13], [1.0, 2.5, 4.0]
    alive = 1.0 if task.env.terminates else 0.0
    fns = [target_speed_reward(t, alive) for t in targets]
    ppos = [PPO(task, [fn], cfg, seeds=[s]) for fn, s in zip(fns, seeds, strict=True)]
    b = PPO(task, fns, cfg, seeds=seeds)
    bro = b.collect_rollouts()
    blogs = b.compute_rewards(bro)
    for log, upd in zip(blogs, b.update(bro), strict=True):
        log.update(upd)
    for k, ppo in enumerate(ppos):
        ro = ppo.collect_rollouts()
        log = ppo.compute_rewards(ro)[0]
        log.update(ppo.update(ro)[0])
        assert log == blogs[k]
        _assert_same_rollout(ro.runs[0], bro.runs[k])
        np.testing.assert_allclose(b.theta[k], ppo.theta[0], rtol=0, atol=1e-6)
        np.testing.assert_array_equal(b.theta[k], ppo.theta[0])  # in fact bit-identical
        np.testing.assert_array_equal(b.adam_m[k], ppo.adam_m[0])
        np.testing.assert_array_equal(b.adam_v[k], ppo.adam_v[0])
        assert b.adam_t[k] == ppo.adam_t[0]
    steps = 4 * cfg.batch_size
    results = b.learn(steps)
    for k, ppo in enumerate(ppos):
        ref = ppo.learn(steps)[0]
        assert _strip(results[k].logs) == _strip(ref.logs)
        np.testing.assert_array_equal(results[k].policy.theta, ref.policy.theta)
        np.testing.assert_array_equal(results[k].policy.obs_rms.mean, ref.policy.obs_rms.mean)
        np.testing.assert_array_equal(results[k].policy.obs_rms.var, ref.policy.obs_rms.var)
        assert results[k].policy.obs_rms.count == ref.policy.obs_rms.count
    v = [res.logs[-1]["mean_velocity"] for res in results]
    assert len(set(v)) == 3  # three different runs, not one run three times


def test_swapping_two_runs_reward_functions_swaps_their_outcomes():
    """Runs 0 and 1 share a seed and differ only in their reward; swapping the rewards swaps the
    results exactly, and run 2 is untouched: nothing of one run leaks into another."""
    r_slow, r_fast, r_mid = target_speed_reward(0.0), target_speed_reward(4.0), target_speed_reward(2.0)
    seeds = [4, 4, 9]
    a = PPO(HC, [r_slow, r_fast, r_mid], SMALL, seeds=seeds).learn(3 * SMALL.batch_size)
    b = PPO(HC, [r_fast, r_slow, r_mid], SMALL, seeds=seeds).learn(3 * SMALL.batch_size)
    assert not np.array_equal(a[0].policy.theta, a[1].policy.theta)  # the reward matters
    for i, j in ((0, 1), (1, 0), (2, 2)):
        np.testing.assert_array_equal(a[i].policy.theta, b[j].policy.theta)
        assert _strip(a[i].logs) == _strip(b[j].logs)


class _Killed(Exception):
    pass


def test_killed_and_resumed_batch_equals_an_unbroken_one(tmp_path):
    """train killed after rollout 3 (last checkpoint: rollout 2), then called again, ends where
    an unbroken run ends: parameters, normalisers and every log. Hopper (episode resets from the env
    generators), KL anchor (references in the state) and RND (torch state) on the path."""
    cfg = PPOConfig(n_envs=4, n_steps=32, kl_beta=0.05, rnd_coef=0.5, target_kl=0.01)
    fns = [target_speed_reward(t, 1.0) for t in (0.5, 1.5)]
    total = 5 * cfg.batch_size
    unbroken = train(HOP, fns, total, cfg, seeds=[1, 2])

    def kill_after_three(logs):
        if logs[0]["steps"] == 3 * cfg.batch_size:
            raise _Killed

    ckpt = tmp_path / "ckpt"
    with pytest.raises(_Killed):
        train(HOP, fns, total, cfg, [1, 2], checkpoint_dir=ckpt, checkpoint_every=2, progress=kill_after_three)
    assert sorted(p.name for p in ckpt.iterdir()) == [STATE_FILE]  # no temporary left behind
    assert PPO.resume(ckpt, HOP, fns).steps == 2 * cfg.batch_size
    resumed = train(HOP, fns, total, cfg, seeds=[1, 2], checkpoint_dir=ckpt, checkpoint_every=2)
    for u, r in zip(unbroken, resumed, strict=True):
        assert r.steps == u.steps == total
        np.testing.assert_array_equal(r.policy.theta, u.policy.theta)
        np.testing.assert_array_equal(r.policy.obs_rms.mean, u.policy.obs_rms.mean)
        assert r.policy.obs_rms.count == u.policy.obs_rms.count
        assert _strip(r.logs) == _strip(u.logs)
    # finished: calling it again trains nothing and returns the same policies
    again = train(HOP, fns, total, cfg, seeds=[1, 2], checkpoint_dir=ckpt)
    np.testing.assert_array_equal(again[0].policy.theta, unbroken[0].policy.theta)


def test_resume_restores_the_envs_mid_episode_exactly(tmp_path):
    """State saved mid-episode (episode clocks, MuJoCo state, reset generators) gives the same next
    rollouts, truncations (time limit shortened to 24 steps so they happen) and bootstraps included."""
    fns = [target_speed_reward(1.0), target_speed_reward(3.0)]
    a = PPO(HC, fns, SMALL, seeds=[0, 1])
    a.env.max_episode_steps = 24
    a.learn(SMALL.batch_size)
    a.save(tmp_path)
    b = PPO.resume(tmp_path, HC, fns)
    b.env.max_episode_steps = 24
    np.testing.assert_array_equal(b.env.elapsed, a.env.elapsed)
    for _ in range(2):
        ra, rb = a.collect_rollouts(), b.collect_rollouts()
        a.compute_rewards(ra)
        b.compute_rewards(rb)
        assert ra.runs[0].truncated.any()
        for k in range(2):
            _assert_same_rollout(ra.runs[k], rb.runs[k])
        a.update(ra)
        b.update(rb)
    np.testing.assert_array_equal(a.theta, b.theta)


def test_a_run_stopped_by_target_kl_is_masked_while_the_others_go_on():
    """Run 0 starts with a narrow policy (log std -2), so its approx_kl passes 1.5 * target_kl early in
    the update; it takes no step from then on (its Adam clock stops with it) while run 1 does all its
    steps. Both equal their runs alone exactly."""
    narrow = ActorCritic(17, 6, seed=0, init_log_std=-2.0)
    fn = target_speed_reward(2.0)
    b = PPO(HC, [fn, fn], SMALL, seeds=[0, 0], inits=[narrow, None])
    bro = b.collect_rollouts()
    b.compute_rewards(bro)
    logs = b.update(bro)
    full = SMALL.n_epochs * (SMALL.batch_size // SMALL.minibatch_size)
    assert logs[0]["early_stop"] and logs[0]["grad_steps"] < full
    assert not logs[1]["early_stop"] and logs[1]["grad_steps"] == full
    assert list(b.adam_t) == [logs[0]["grad_steps"], full]
    for k, init in enumerate((narrow, None)):
        ppo = PPO(HC, [fn], SMALL, seeds=[0], inits=[init])
        ro = ppo.collect_rollouts()
        ppo.compute_rewards(ro)
        assert ppo.update(ro)[0] == logs[k]
        np.testing.assert_array_equal(ppo.theta[0], b.theta[k])


def test_bad_batches_are_refused_with_a_reason(tmp_path):
    fn = target_speed_reward(1.0)
    with pytest.raises(ValueError, match="seeds"):
        PPO(HC, [fn, fn], SMALL, seeds=[0])
    with pytest.raises(ValueError, match="warm-start"):
        PPO(HC, [fn], SMALL, inits=[ActorCritic(11, 3)])
    with pytest.raises(ValueError, match="differ"):
        PPO(HC, [fn, fn], SMALL, inits=[ActorCritic(17, 6, hidden=32), None])
    b = PPO(HC, [fn, fn], SMALL)
    b.save(tmp_path)
    with pytest.raises(ValueError, match="2 runs"):
        PPO.resume(tmp_path, HC, [fn])
    with pytest.raises(ValueError, match="task"):
        PPO.resume(tmp_path, HOP, [fn, fn])


def test_runs_split_over_two_processes_are_bit_for_bit_the_one_process_batch(tmp_path):
    """train(workers=2): three runs (Hopper, KL anchor, RND) in two forked processes give exactly the
    parameters, normalisers and logs of one process; a second call on the same checkpoint directory finds
    both parts finished and trains nothing; a one-process state there is refused rather than mixed."""
    cfg = PPOConfig(n_envs=4, n_steps=32, kl_beta=0.05, rnd_coef=0.5)
    fns = [target_speed_reward(t, 1.0) for t in (0.5, 1.5, 2.5)]
    start = ActorCritic(11, 3, seed=9)
    args = (HOP, fns, 3 * cfg.batch_size, cfg, [1, 2, 3], [None, start, None], [None, None, start])
    one = train(*args)
    ckpt = tmp_path / "ckpt"
    two = train(*args, checkpoint_dir=ckpt, workers=2)
    assert sorted(p.name for p in ckpt.iterdir()) == ["part-0-of-2", "part-1-of-2"]
    for a, b in zip(one, two, strict=True):
        assert a.steps == b.steps == 3 * cfg.batch_size
        np.testing.assert_array_equal(a.policy.theta, b.policy.theta)
        np.testing.assert_array_equal(a.policy.obs_rms.var, b.policy.obs_rms.var)
        assert _strip(a.logs) == _strip(b.logs)
    again = train(*args, checkpoint_dir=ckpt, workers=2)  # resumed from the parts' final states
    np.testing.assert_array_equal(again[2].policy.theta, one[2].policy.theta)
    train(*args[:3], cfg, [1, 2, 3], checkpoint_dir=tmp_path / "single")
    with pytest.raises(ValueError, match="one process"):
        train(*args, checkpoint_dir=tmp_path / "single", workers=2)
    with pytest.raises(ValueError, match="progress"):
        train(*args, workers=2, progress=True)
