"""The transfer experiment's grid on the tiny pool: its shape, where its start points come from,
resumption, and the plastic variant's start (same behaviour, fresh critic, forgetful normaliser)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from curripo_core.config import PPOConfig
from curripo_core.policy import load_checkpoint, make_pi0
from curripo_core.pool import build_pool
from curripo_core.tasks import get_task
from curripo_core.transfer import TransferConfig, plastic_start, run_transfer, transfer_figure

TINY = TransferConfig(
    stage_steps=2048,
    targets=(1.0, 2.0),
    running=(1.0,),
    pool_profile="tiny",
    eval_episodes=1,
    eval_horizon=100,
    bank_pairs=200,
    bank_max_steps=200,
)


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("data")
    build_pool("hc-1d", "tiny", d)
    return d


@pytest.fixture(scope="module")
def grid(tmp_path_factory, data_dir):
    out = tmp_path_factory.mktemp("transfer")
    return out, run_transfer(TINY, out, data_dir, log=lambda m: None)


@pytest.mark.slow  # the transfer grid's module fixture trains it (~35 s)
def test_the_grid_has_every_start_target_and_variant(grid):
    _, res = grid
    for v in ("paper", "beta0", "plastic"):
        g = res["grid"][v]
        assert g["starts"] == ["pi0", "slow", "run1"] and g["targets"] == [1.0, 2.0]
        assert np.array(g["G"]).shape == (3, 2) and np.isfinite(g["G"]).all()
        assert g["gain"][0] == [0.0, 0.0]  # the pi_0 row is the reference
    # from pi_0 the plastic stage is the paper stage (pi_0's critic is fresh, its normaliser empty)
    assert res["grid"]["plastic"]["G"][0] == res["grid"]["paper"]["G"][0]
    assert {c["steps"] for c in res["cells"]} == {2048}


@pytest.mark.slow  # the transfer grid's module fixture trains it (~35 s)
def test_the_slow_start_is_pi0s_stage_for_the_slow_user_and_a_running_start_the_nearest_speed(grid):
    out, res = grid
    slow, _ = load_checkpoint(out / "cells" / "pi0-u0-paper.safetensors")
    assert res["starts"]["slow"]["cell"] == "pi0-u0-paper"
    round1 = {f"pi0-u{c['user']}-{c['variant']}": c["velocity"] for c in res["cells"] if c["start"] == "pi0"}
    key = res["starts"]["run1"]["cell"]
    assert key != "pi0-u0-paper" and not key.endswith("plastic")
    others = [v for k, v in round1.items() if k != "pi0-u0-paper" and not k.endswith("plastic")]
    assert abs(round1[key] - 1.0) == min(abs(v - 1.0) for v in others)
    run1, _ = load_checkpoint(out / "cells" / f"{key}.safetensors")
    # a stage from a start with beta > 0 stays close to it: its KL to the start is small but not zero
    kl = [c["kl_ref"] for c in res["cells"] if c["start"] == "slow" and c["variant"] == "paper"]
    assert all(k is not None and 0 < k < 1 for k in kl)
    assert not np.array_equal(slow.theta, run1.theta)


@pytest.mark.slow  # the transfer grid's module fixture trains it (~35 s)
def test_a_finished_grid_resumes_without_training_and_refuses_another_setting(grid, data_dir):
    out, res = grid
    before = {p.name: p.stat().st_mtime_ns for p in (out / "cells").iterdir()}
    again = run_transfer(TINY, out, data_dir, log=lambda m: None)
    assert again["grid"] == res["grid"]
    assert {p.name: p.stat().st_mtime_ns for p in (out / "cells").iterdir()} == before
    with pytest.raises(ValueError, match="another setting"):
        run_transfer(TransferConfig(**{**TINY.__dict__, "seed": 1}), out, data_dir)
    assert json.loads((out / "setting.json").read_text())["seed"] == 0


@pytest.mark.slow  # the transfer grid's module fixture trains it (~35 s)
def test_the_figure_draws_one_heatmap_per_variant(grid, tmp_path):
    _, res = grid
    path = transfer_figure(res, tmp_path / "t.png")
    assert path.stat().st_size > 10_000


def test_a_plastic_start_acts_as_its_start_with_a_fresh_critic_and_a_short_memory():
    cfg = PPOConfig()
    start = make_pi0(17, 6, cfg, 0)
    rng = np.random.default_rng(0)
    start.obs_rms.update(rng.normal(3.0, 2.0, (50_000, 17)))
    start.p["critic.w3"][:] += 1.0
    p = plastic_start(start, cfg, seed=5)
    x = rng.normal(size=(64, 17))
    np.testing.assert_array_equal(p.actor(p.normalize(x)).mu, start.actor(start.normalize(x)).mu)
    assert not np.allclose(p.value(p.normalize(x)), start.value(start.normalize(x)))
    assert p.obs_rms.count == cfg.n_envs * cfg.n_steps < start.obs_rms.count
    np.testing.assert_array_equal(p.obs_rms.mean, start.obs_rms.mean)


def test_the_config_refuses_unknown_variants_and_running_starts_outside_the_targets():
    with pytest.raises(ValueError, match="variant"):
        TransferConfig(variants=("paper", "bogus"))
    with pytest.raises(ValueError, match="running"):
        TransferConfig(running=(1.0, 1.0))


@pytest.mark.slow  # the transfer grid's module fixture trains it (~35 s)
def test_a_batched_cell_is_the_separate_stage_its_seed_start_and_anchor_say(grid):
    """Cell (slow, user 1, paper): PPO from the slow start, KL-anchored to it, seed seed*100000 + index."""
    from dataclasses import replace

    from curripo_core.ppo import train_ppo
    from curripo_core.reward_bank import load_bank, user_reward

    out, res = grid
    bank, stats, _ = load_bank(out / "bank.safetensors")
    slow, _ = load_checkpoint(out / "cells" / "pi0-u0-paper.safetensors")
    index = 2 * len(TINY.speeds) + 1 + TINY.variants.index("paper")  # round 1 has 2 variants x 3 users
    r = train_ppo(
        get_task("hc-1d"),
        user_reward(bank, stats, 1),
        TINY.stage_steps,
        replace(PPOConfig(), kl_beta=TINY.beta),
        seed=TINY.seed * 100_000 + index,
        init=slow,
        ref=slow,
    )
    cell, _ = load_checkpoint(out / "cells" / "slow-u1-paper.safetensors")
    np.testing.assert_array_equal(cell.theta, r.policy.theta)


@pytest.mark.slow  # a grid run twice (~40 s)
def test_a_grid_killed_while_writing_a_batchs_cells_resumes_to_the_same_result(grid, data_dir, tmp_path):
    """A kill between two cells of one batch leaves the batch's state; the rerun finishes that batch
    (only the cells not yet written) and the grid comes out as an unbroken run's."""
    _, unbroken = grid
    out = tmp_path / "killed"
    written = []

    def killing_log(msg: str) -> None:
        if msg.startswith("pi0-u"):
            written.append(msg)
            if len(written) == 2:
                raise KeyboardInterrupt("killed after the second cell of the first batch")

    with pytest.raises(KeyboardInterrupt):
        run_transfer(TINY, out, data_dir, log=killing_log)
    assert (out / "batch-scratch-paper" / "cells.json").exists()
    again = run_transfer(TINY, out, data_dir, log=lambda m: None)
    assert again["grid"] == unbroken["grid"]
    assert not any(p.name.startswith("batch-") for p in out.iterdir())
