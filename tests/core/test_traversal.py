"""The traversal's rules on hand-built comp tables, and its loop in a cheap 1-D world (no PPO).

The world: a policy's "speed" is stored in its log-std vector (so it survives a checkpoint round
trip); a stage for user u moves the speed at most 1 toward u's target; comp = exp(-(s - c_u)^2).
"""

from dataclasses import replace

import numpy as np
import pytest

from curripo_core.policy import ActorCritic
from curripo_core.traversal import (
    Traversal,
    TraversalConfig,
    TraversalState,
    WakeNode,
    best_checkpoint,
    coverage,
    grow_state,
    reuse_triggered,
    select_next,
    serve,
    stop_explained,
    stop_reason,
    wake_is_tree,
)


def state_from(comp, users=None, parents=None, uses=None, last_start=None, last_stage=None, steps_used=0):
    comp = np.asarray(comp, dtype=float)
    W, N = comp.shape
    users = users or [None] + [0] * (W - 1)
    parents = parents or [None] + list(range(W - 1))
    wake = [
        WakeNode(index=i, parent=parents[i], user=users[i], stage=i, steps=0 if i == 0 else 10, wall_time_s=0.0)
        for i in range(W)
    ]
    st = TraversalState(n_users=N, wake=wake, comp=comp.tolist(), steps_used=steps_used)
    if uses is not None:
        st.uses, st.last_start, st.last_stage = list(uses), list(last_start), list(last_stage)
    return st


CFG = TraversalConfig(c_lo=0.6, c_stop=0.9, q=2, stage_steps=10, budget_steps=1000)


def test_admissible_least_covered_pick():
    # user 0 covered .95, user 1 .7, user 2 .65, user 3 .3 (not admissible): the least-covered admissible
    st = state_from([[0.95, 0.7, 0.65, 0.3]], users=[None])
    sel = select_next(st, CFG)
    assert (sel.user, sel.start, sel.reuse) == (2, 0, False)


def test_ties_toward_most_recent_checkpoint():
    comp = np.array([[0.7, 0.1], [0.7, 0.2], [0.5, 0.2]])
    assert best_checkpoint(comp, 0) == 1
    assert best_checkpoint(comp, 1) == 2
    st = state_from(comp, users=[None, 1, 1], uses=[0, 2], last_start=[None, 1], last_stage=[None, 2])
    sel = select_next(st, CFG)
    assert (sel.user, sel.start) == (0, 1)


def test_branches_from_an_older_checkpoint():
    # node 2 (the newest) is worse for user 1 than node 1: CurriPO starts there, Chain from the newest.
    comp = [[0.6, 0.2, 0.0], [0.9, 0.7, 0.1], [0.95, 0.3, 0.65]]
    st = state_from(
        comp, users=[None, 0, 2], parents=[None, 0, 1], uses=[1, 0, 1], last_start=[0, None, 1], last_stage=[1, None, 2]
    )
    sel = select_next(st, CFG)
    # user 2's last stage produced the newest node, so nothing newer can trigger its reuse.
    assert not reuse_triggered(st, 2)
    assert (sel.user, sel.start) == (1, 1)
    chain = select_next(st, TraversalConfig(c_lo=0.6, c_stop=0.9, branch=False, stage_steps=10, budget_steps=1000))
    assert (chain.user, chain.start) == (1, 2)


def test_reuse_trigger_and_cap():
    # user 1 was optimised from node 0 (comp .62) producing node 1 (.64); node 2 from user 0's stage scores .8
    comp = [[0.95, 0.62], [0.95, 0.64], [0.97, 0.8]]
    base = dict(users=[None, 1, 0], parents=[None, 0, 0])
    st = state_from(comp, **base, uses=[1, 1], last_start=[0, 0], last_stage=[2, 1])
    assert reuse_triggered(st, 1)
    sel = select_next(st, CFG)
    assert (sel.user, sel.start, sel.reuse) == (1, 2, True)
    # q = 0 (No reuse), or every reuse spent (1 + q stages): not selectable -> no candidate
    assert select_next(st, TraversalConfig(q=0, stage_steps=10, budget_steps=1000)) is None
    st2 = state_from(comp, **base, uses=[1, 3], last_start=[0, 0], last_stage=[2, 1])
    assert select_next(st2, CFG) is None
    # the user's own new checkpoint does not trigger reuse, nor does a newer one that is not better
    st3 = state_from(
        [[0.95, 0.62], [0.95, 0.64], [0.97, 0.6]], **base, uses=[1, 1], last_start=[0, 0], last_stage=[2, 1]
    )
    assert not reuse_triggered(st3, 1)


def test_stop_conditions():
    assert stop_reason(state_from([[0.9, 0.95]]), CFG) == "coverage"
    assert stop_reason(state_from([[0.5, 0.95]], steps_used=1000), CFG) == "budget"
    assert stop_reason(state_from([[0.5, 0.95]], steps_used=990), CFG) is None
    # user 1 is above c_stop but never optimised: still a candidate (the paper's U_k); user 0 is not admissible
    assert select_next(state_from([[0.5, 0.95]]), CFG).user == 1


def test_serve_is_argmax_with_recent_ties():
    comp = np.array([[0.1, 0.9, 0.3], [0.8, 0.9, 0.2], [0.8, 0.1, 0.25]])
    assert serve(comp).tolist() == [2, 1, 0]
    assert np.allclose(coverage(comp), [0.8, 0.9, 0.3])


# ---------------------------------------------------------------------- the loop in a toy world
TARGETS = np.array([0.0, 0.7, 1.4, 2.1, 2.8, 3.5, 6.5])  # neighbours 0.7 apart: comp exp(-0.49) = 0.61 >= c_lo


def speed(p: ActorCritic) -> float:
    return float(p.p["log_std"][0])


def toy_stage(start: ActorCritic, user: int, k: int, steps: int = 10):
    s = speed(start)
    new = start.copy()
    new.p["log_std"][0] = s + float(np.clip(TARGETS[user] - s, -1.0, 1.0))
    return new, steps, {"kl_ref": abs(speed(new) - s)}


def toy_probe(policy: ActorCritic, index: int) -> np.ndarray:
    return np.exp(-((speed(policy) - TARGETS) ** 2))


def pi0() -> ActorCritic:
    p = ActorCritic(3, 1, hidden=4, seed=0)
    p.p["log_std"][0] = 0.0
    return p


def test_toy_traversal_climbs_and_wake_is_tree(tmp_path):
    cfg = TraversalConfig(c_lo=0.6, c_stop=0.9, q=2, stage_steps=10, budget_steps=400)
    events = []
    res = Traversal(cfg, len(TARGETS), pi0(), toy_stage, toy_probe, out_dir=tmp_path, callback=events.append).run()
    assert wake_is_tree(res.wake)
    assert res.state.stop_reason == "no_candidate"  # user 6 (6.5) is 2.5 beyond the last stepping stone
    cov = res.coverage
    assert np.all(cov[:6] >= 0.9) and cov[6] < 0.6
    # stepping stones: each user's served checkpoint descends from those of slower users
    served = res.assignment
    assert [speed(res.policies[w]) for w in served[:6]] == pytest.approx(TARGETS[:6], abs=1e-6)
    # stepping stones: the path from pi_0 to user 5's checkpoint optimised 0.7, 1.4, 2.1, 2.8, then 3.5
    path, w = [], served[5]
    while res.wake[w].parent is not None:
        path.append(res.wake[w].user)
        w = res.wake[w].parent
    assert [TARGETS[u] for u in path[::-1]] == pytest.approx([0.7, 1.4, 2.1, 2.8, 3.5])
    assert [e["event"] for e in events][-1] == "done"
    assert all(n.kl_ref is not None for n in res.wake[1:])


def test_budget_stop_and_chain(tmp_path):
    cfg = TraversalConfig(stage_steps=10, budget_steps=30)
    res = Traversal(cfg, len(TARGETS), pi0(), toy_stage, toy_probe).run()
    assert res.state.stop_reason == "budget" and len(res.wake) == 4 and res.state.steps_used == 30
    chain = Traversal(
        TraversalConfig(stage_steps=10, budget_steps=400, branch=False), len(TARGETS), pi0(), toy_stage, toy_probe
    ).run()
    assert all(n.parent == n.index - 1 for n in chain.wake[1:])
    assert max(chain.state.uses) == 1


class Killed(Exception):
    pass


def test_resume_after_kill_gives_same_wake(tmp_path):
    cfg = TraversalConfig(c_lo=0.6, c_stop=0.9, q=2, stage_steps=10, budget_steps=400)
    full = Traversal(cfg, len(TARGETS), pi0(), toy_stage, toy_probe).run()

    def kill_at_stage_3(ev):
        if ev["event"] == "stage_start" and ev["stage"] == 3:
            raise Killed

    d = tmp_path / "run"
    with pytest.raises(Killed):
        Traversal(cfg, len(TARGETS), pi0(), toy_stage, toy_probe, out_dir=d, callback=kill_at_stage_3).run()
    partial = Traversal(cfg, len(TARGETS), pi0(), toy_stage, toy_probe, out_dir=d)
    assert len(partial.state.wake) == 3 and partial.state.stop_reason is None
    resumed = partial.run()
    key = lambda r: [(n.parent, n.user, n.stage, n.steps) for n in r.wake]  # noqa: E731
    assert key(resumed) == key(full)
    assert resumed.assignment.tolist() == full.assignment.tolist()
    assert resumed.state.comp == full.state.comp
    # a finished run re-opened does nothing more
    again = Traversal(cfg, len(TARGETS), pi0(), toy_stage, toy_probe, out_dir=d).run()
    assert key(again) == key(full)
    with pytest.raises(ValueError, match="config"):
        Traversal(TraversalConfig(c_lo=0.5), len(TARGETS), pi0(), toy_stage, toy_probe, out_dir=d)


def test_bad_probe_row_fails_loudly():
    with pytest.raises(ValueError, match="comp row"):
        Traversal(CFG, 3, pi0(), toy_stage, lambda p, i: np.array([0.5, np.nan, 0.1])).run()


def test_config_validation():
    with pytest.raises(ValueError, match="q must"):
        TraversalConfig(q=-1)
    with pytest.raises(ValueError, match="reuse_margin"):
        TraversalConfig(reuse_margin=float("inf"))
    with pytest.raises(ValueError, match="on_empty"):
        TraversalConfig(on_empty="wait")
    with pytest.raises(ValueError, match="c_lo"):
        TraversalConfig(c_lo=1.5)


@pytest.mark.parametrize(
    "field, value",
    [
        ("beta", float("inf")),
        ("beta", float("nan")),
        ("beta", 1e999),
        ("beta", 101.0),
        ("c_lo", float("nan")),
        ("c_stop", float("inf")),
    ],
)
def test_traversal_config_refuses_non_finite_and_huge_floats(field, value):
    with pytest.raises(ValueError, match=field):
        TraversalConfig(**{field: value})


# ---------------------------------------------------------------- reuse count, margin, empty U_k
def _reused_once_state(uses: int):
    """User 1 optimised from node 0 (.62) into node 1 (.64); node 2, from user 0's stage, scores .8 for it."""
    comp = [[0.95, 0.62], [0.95, 0.64], [0.97, 0.8]]
    return state_from(
        comp, users=[None, 1, 0], parents=[None, 0, 0], uses=[1, uses], last_start=[0, 0], last_stage=[2, 1]
    )


def test_q_counts_reuses_after_the_first_stage():
    # q = 0 (No reuse): a user optimised once is never selected again, however much better a new node is
    assert select_next(_reused_once_state(1), replace(CFG, q=0)) is None
    # q = 1: one reuse, so a user with 1 stage may go again, one with 2 stages (1 reuse spent) may not
    assert select_next(_reused_once_state(1), replace(CFG, q=1)).user == 1
    assert select_next(_reused_once_state(2), replace(CFG, q=1)) is None
    # the paper's q = 2: two reuses, so the third stage of a user is allowed and the fourth is not
    assert select_next(_reused_once_state(2), CFG).user == 1
    assert select_next(_reused_once_state(3), CFG) is None


def test_a_reuse_margin_ignores_gains_within_the_probes_noise():
    # seed 0's stage 4: competence .996 against .992 at the old start, each with standard error .01
    st = state_from(
        [[0.95, 0.992], [0.95, 0.99], [0.97, 0.996]],
        users=[None, 1, 0],
        parents=[None, 0, 0],
        uses=[1, 1],
        last_start=[0, 0],
        last_stage=[2, 1],
    )
    st.comp_se = [[0.01, 0.01]] * 3
    assert reuse_triggered(st, 1)  # the paper: any improvement
    assert not reuse_triggered(st, 1, margin=1.0)  # .004 < 1 * sqrt(2) * .01
    st.comp[2][1] = 0.999
    st.comp[0][1] = 0.95
    assert reuse_triggered(st, 1, margin=1.0)  # .049 > .014
    assert select_next(st, replace(CFG, reuse_margin=1.0)).user == 1


def test_a_state_saved_without_standard_errors_reads_them_as_zero():
    st = _reused_once_state(1)
    st.comp_se = []
    assert reuse_triggered(st, 1, margin=5.0)  # .8 - .62 > 5 * 0


def test_an_empty_admissible_set_stops_or_falls_back_to_the_closest_unserved_user():
    # nobody reaches c_lo .6: user 2 is the closest (.5); user 0 already at c_stop is not "unserved"
    st = state_from(
        [[0.2, 0.3, 0.5], [0.1, 0.45, 0.4]],
        users=[None, 1],
        uses=[0, 1, 0],
        last_start=[None, 0, None],
        last_stage=[None, 1, None],
    )
    assert select_next(st, CFG) is None
    sel = select_next(st, replace(CFG, on_empty="closest"))
    assert (sel.user, sel.start, sel.fallback, sel.reuse) == (2, 0, True, False)
    # user 1 at .7 is admissible but spent (its own node cannot trigger its reuse): still the fallback
    st.comp[1][1] = 0.7
    assert select_next(st, replace(CFG, on_empty="closest")).fallback
    # once a selectable user is admissible, Eq. pick chooses as the paper does
    st.comp[1][2] = 0.65
    sel = select_next(st, replace(CFG, on_empty="closest"))
    assert (sel.user, sel.start, sel.fallback) == (2, 1, False)


def test_on_empty_fresh_starts_a_far_user_from_pi0_and_a_near_one_from_its_best_checkpoint():
    """Issue 17 part 3: a user below c_lo (nobody admissible) gets a stage from the wake's root, not
    from the slow gait that serves it best; an admissible user still starts where Eq. pick says."""
    st = state_from(
        [[0.2, 0.3, 0.1], [0.1, 0.5, 0.4], [0.3, 0.2, 0.45]],
        users=[None, 0, 0],
        parents=[None, 0, 1],
        uses=[1, 0, 0],
        last_start=[1, None, None],
        last_stage=[2, None, None],
    )
    far = select_next(st, replace(CFG, on_empty="fresh"))  # user 1 is the closest (.5), best at checkpoint 1
    assert (far.user, far.start, far.fallback) == (1, 0, True)
    assert select_next(st, replace(CFG, on_empty="closest")).start == 1  # the warm start it replaces
    assert select_next(st, replace(CFG, on_empty="fresh", branch=False)).start == 2  # Chain: the newest, always
    st.comp[1][2] = 0.65  # user 2 admissible at checkpoint 1: a short hop, warm as the paper does
    near = select_next(st, replace(CFG, on_empty="fresh"))
    assert (near.user, near.start, near.fallback) == (2, 1, False)


def test_pick_uncovered_gives_a_covered_users_reuse_to_the_unserved_user_nearest_the_frontier():
    """The paper's U_k keeps a covered user (C >= c_stop) whose reuse triggers, and Eq. pick takes it while nobody
    uncovered is admissible; pick = "uncovered" leaves it out, so on_empty's choice gets the stage (or the traversal
    stops, saying why); an uncovered admissible user is picked alike by both."""
    st = state_from(
        [[0.5, 0.2, 0.1], [0.92, 0.3, 0.2], [0.96, 0.5, 0.3]],  # user 0 covered; 1 spent; 2 far (.3 < c_lo)
        users=[None, 0, 1],
        parents=[None, 0, 1],
        uses=[1, 1, 0],
        last_start=[0, 1, None],
        last_stage=[1, 2, None],
    )
    assert reuse_triggered(st, 0) and not reuse_triggered(st, 1)
    paper = select_next(st, replace(CFG, on_empty="closest"))
    assert (paper.user, paper.start, paper.reuse, paper.fallback) == (0, 2, True, False)
    uncovered = replace(CFG, pick="uncovered")
    assert select_next(st, uncovered) is None
    said = stop_explained(st, uncovered, "no_candidate")
    assert "1 covered users are not picked (pick 'uncovered')" in said and "below c_lo 0.6" in said
    closest = select_next(st, replace(uncovered, on_empty="closest"))
    assert (closest.user, closest.start, closest.fallback) == (2, 2, True)
    fresh = select_next(st, replace(uncovered, on_empty="fresh"))
    assert (fresh.user, fresh.start, fresh.fallback) == (2, 0, True)
    st.comp[1][2] = 0.7  # user 2 admissible and uncovered: Eq. pick's least covered under both rules
    for cfg in (CFG, uncovered):
        sel = select_next(st, cfg)
        assert (sel.user, sel.start, sel.fallback) == (2, 1, False)
    with pytest.raises(ValueError, match="pick must be one of paper, uncovered"):
        TraversalConfig(pick="all")


def test_a_hopper_like_start_where_every_competence_is_zero_still_starts_with_closest():
    st = state_from([[0.0, 0.0, 0.0]], users=[None])
    assert select_next(st, CFG) is None
    sel = select_next(st, replace(CFG, on_empty="closest"))
    assert (sel.user, sel.start, sel.fallback) == (0, 0, True)


def test_a_traversal_that_runs_no_stage_says_so_and_why():
    # the toy world with pi_0 at speed -3, 3 m/s from the slowest user: nobody is admissible
    far = pi0()
    far.p["log_std"][0] = -3.0
    res = Traversal(CFG, len(TARGETS), far, toy_stage, toy_probe).run()
    assert res.state.stop_reason == "no_candidate" and len(res.wake) == 1
    detail = res.state.stop_detail
    assert detail.startswith("no stage ran: ") and "7 users are below c_lo 0.6" in detail and "user 0" in detail
    # with the fallback it walks to the closest user first and then climbs as usual
    out = Traversal(replace(CFG, on_empty="closest"), len(TARGETS), far, toy_stage, toy_probe).run()
    assert out.wake[1].user == 0 and out.wake[1].info.get("fallback") is True
    assert wake_is_tree(out.wake) and out.state.stop_detail
    assert coverage(out.state.comp_array)[:6].min() > 0.9  # every user the toy world can reach is covered


def test_a_state_saved_when_q_counted_every_stage_is_refused_not_reread():
    st = state_from([[0.5, 0.7]]).to_dict()
    assert TraversalState.from_dict(st).comp_se == [[0.0, 0.0]]  # no se saved: zeros, one row per node
    with pytest.raises(ValueError, match="fresh directory"):
        TraversalState.from_dict({**st, "version": 1})


# ---------------------------------------------------------------------- start_rule "race" in a trap world
TRAP_TARGETS = np.array([2.0, 2.4, 6.0])


def trap_stage(start: ActorCritic, user: int, k: int, steps: int):
    """From pi_0 (speed 0) a stage moves up to 0.6 a step but stops 0.1 short of the target (a young
    gait is rough); from any other start, whose gait is a trap for a long hop, it moves up to 0.1 a step
    divided by the hop still to go (at least 1), and lands exactly."""
    s = speed(start)
    d = TRAP_TARGETS[user] - s
    if s == 0.0:
        d = d - 0.1 * np.sign(d)
    move = 0.6 * steps if s == 0.0 else 0.1 * steps / max(1.0, abs(d))
    new = start.copy()
    new.p["log_std"][0] = s + float(np.clip(d, -move, move))
    return new, steps, {"mean_velocity": speed(new)}


def trap_probe(policy: ActorCritic, index: int) -> np.ndarray:
    return np.exp(-(((speed(policy) - TRAP_TARGETS) / 2.0) ** 2))


def test_race_gives_a_far_user_the_fresh_stage_and_a_near_one_the_warm_stage(tmp_path):
    cfg = TraversalConfig(c_lo=0.03, c_stop=1.0, q=0, stage_steps=10, budget_steps=30, start_rule="race")
    res = Traversal(cfg, 3, pi0(), trap_stage, trap_probe, out_dir=tmp_path).run()
    assert [(n.user, n.parent) for n in res.wake[1:]] == [(1, 0), (2, 0), (0, 1)]
    # stage 1 starts at pi_0 itself: no race, the whole stage_steps
    assert res.wake[1].steps == 10 and "race" not in res.wake[1].info
    assert speed(res.policies[1]) == pytest.approx(2.3)
    # stage 2, user 2 (wants 6.0), best served by checkpoint 1 (2.3): warm crawls to 2.435, fresh runs to 3.0
    far = res.wake[2].info["race"]
    assert far["kept"] == "fresh" and far["warm_start"] == 1 and far["warm_steps"] == far["fresh_steps"] == 5
    assert far["warm_velocity"] == pytest.approx(2.4351, abs=1e-3) and far["fresh_velocity"] == pytest.approx(3.0)
    assert far["fresh_comp"] > far["warm_comp"] and res.wake[2].steps == 10
    # stage 3, user 0 (wants 2.0), best served by checkpoint 1: warm lands on 2.0, fresh stops at 1.9
    near = res.wake[3].info["race"]
    assert near["kept"] == "warm" and near["warm_start"] == 1 and near["warm_comp"] > near["fresh_comp"]
    assert speed(res.policies[3]) == pytest.approx(2.0)
    assert res.state.steps_used == 30 and res.state.stop_reason == "budget" and wake_is_tree(res.wake)
    # the comp row on record is the kept racer's own probe, and reuse still asks to beat the warm start
    assert res.state.comp[2] == pytest.approx(trap_probe(res.policies[2], 2).tolist())
    assert res.state.last_start[2] == 1
    # the last probe of every wake index is of the checkpoint kept (what a storing probe keeps on disk), the
    # warm racer kept at stage 3 included (the fresh racer was probed after it)
    last: dict[int, float] = {}

    def recording_probe(policy: ActorCritic, index: int) -> np.ndarray:
        last[index] = speed(policy)
        return trap_probe(policy, index)

    kept = Traversal(cfg, 3, pi0(), trap_stage, recording_probe).run()
    assert kept.wake[3].info["race"]["kept"] == "warm"
    assert [last[n.index] for n in kept.wake] == pytest.approx([speed(p) for p in kept.policies])
    # the paper's rule in the same world: the far user gets the warm crawl
    paper = Traversal(replace(cfg, start_rule="best"), 3, pi0(), trap_stage, trap_probe).run()
    assert paper.wake[2].user == 2 and paper.wake[2].parent == 1
    assert speed(paper.policies[2]) < speed(res.policies[2])
    # a race resumes like any stage: killed before stage 3, the rerun gives the same wake
    d = tmp_path / "killed"

    def kill_at_stage_3(ev):
        if ev["event"] == "stage_start" and ev["stage"] == 3:
            raise Killed

    with pytest.raises(Killed):
        Traversal(cfg, 3, pi0(), trap_stage, trap_probe, out_dir=d, callback=kill_at_stage_3).run()
    again = Traversal(cfg, 3, pi0(), trap_stage, trap_probe, out_dir=d).run()
    assert [(n.user, n.parent, n.info) for n in again.wake] == [(n.user, n.parent, n.info) for n in res.wake]


def test_race_is_not_run_by_chain_and_bad_rules_are_refused():
    cfg = TraversalConfig(c_lo=0.03, c_stop=1.0, stage_steps=10, budget_steps=30, start_rule="race", branch=False)
    res = Traversal(cfg, 3, pi0(), trap_stage, trap_probe).run()
    assert len(res.wake) == 4 and all(n.parent == n.index - 1 and "race" not in n.info for n in res.wake[1:])
    with pytest.raises(ValueError, match="start_rule must be one of best, race"):
        TraversalConfig(start_rule="fastest")


def test_a_stages_ppo_takes_the_traversals_kl_weight_form_and_early_stop_and_defaults_change_nothing():
    from curripo_core.config import PPOConfig
    from curripo_core.traversal import stage_ppo_config

    base = PPOConfig()
    assert stage_ppo_config(base, TraversalConfig()) == replace(base, kl_beta=0.01)  # the paper's stage as before
    got = stage_ppo_config(base, TraversalConfig(beta=0.1, stage_kl_mode="loss", stage_target_kl=0.0))
    assert (got.kl_beta, got.kl_mode, got.target_kl) == (0.1, "loss", None)
    assert stage_ppo_config(base, TraversalConfig(stage_target_kl=0.05)).target_kl == 0.05
    with pytest.raises(ValueError, match="stage_kl_mode must be one of logratio, loss"):
        TraversalConfig(stage_kl_mode="l2")
    with pytest.raises(ValueError, match="stage_target_kl must be in"):
        TraversalConfig(stage_target_kl=2.0)


# ---------------------------------------------------------------------- a wake that grows (grow_state)
def world(targets):
    """The 1-D world's stage and probe for users at ``targets`` (a population of its own)."""
    t = np.asarray(targets, dtype=float)

    def stage(start: ActorCritic, user: int, k: int, steps: int = 10):
        s = speed(start)
        new = start.copy()
        new.p["log_std"][0] = s + float(np.clip(t[user] - s, -1.0, 1.0))
        return new, steps, {"kl_ref": abs(speed(new) - s)}

    return stage, (lambda policy, index: np.exp(-((speed(policy) - t) ** 2)))


GROW_CFG = TraversalConfig(c_lo=0.6, c_stop=0.9, q=2, stage_steps=10, budget_steps=400)
OLD = {"a": 0.0, "b": 0.7, "c": 1.4, "d": 2.1}
NEW = {"f": 3.5, "b": 0.7, "a": 0.0, "e": 2.8, "c": 1.4, "d": 2.1}  # two faster users, columns in another order


def grown(parent, old_keys, new_keys, targets):
    """The continuation's start in the toy world: every inherited policy re-read by the current users' probe."""
    _, probe = world(targets)
    comp = np.stack([probe(p, n.index) for p, n in zip(parent.policies, parent.wake)])
    return grow_state(parent.state, old_keys, new_keys, comp, np.zeros_like(comp)), parent.policies


def test_a_continued_wake_keeps_its_stages_and_grows_only_for_the_users_it_does_not_cover(tmp_path):
    old_keys, new_keys = list(OLD), list(NEW)
    stage, probe = world(list(OLD.values()))
    parent = Traversal(GROW_CFG, len(OLD), pi0(), stage, probe, out_dir=tmp_path / "parent").run()
    assert parent.state.stop_reason == "coverage"
    targets = list(NEW.values())
    start = grown(parent, old_keys, new_keys, targets)
    stage, probe = world(targets)
    events: list[dict] = []
    res = Traversal(
        GROW_CFG, len(NEW), pi0(), stage, probe, out_dir=tmp_path / "grown", start=start, callback=events.append
    ).run()
    W0 = len(parent.wake)
    assert res.state.inherited == W0 and res.state.inherited_steps == parent.state.steps_used
    # the inherited nodes are the parent's, their users now the same people's new columns
    for n, p in zip(res.wake[:W0], parent.wake):
        assert (n.index, n.parent, n.stage, n.steps) == (p.index, p.parent, p.stage, p.steps)
        assert n.user == (None if p.user is None else new_keys.index(old_keys[p.user]))
    assert [speed(q) for q in res.policies[:W0]] == [speed(q) for q in parent.policies]
    # it grew only for the two new users, from the fastest stepping stone on (2.1 -> 2.8 -> 3.5)
    grown_users = [new_keys[n.user] for n in res.wake[W0:]]
    assert sorted(set(grown_users)) == ["e", "f"]
    assert res.wake[W0].parent == next(n.index for n in parent.wake if n.user == old_keys.index("d"))
    assert res.state.stop_reason == "coverage" and wake_is_tree(res.wake)
    assert res.state.stop_detail.endswith(f"after {len(res.wake) - W0} grown stages")
    assert [speed(res.policies[w]) for w in res.assignment] == pytest.approx(targets, abs=1e-6)
    # its budget is its own: only the new stages count, and the whole grown wake cost fewer steps than a fresh one
    assert res.state.steps_used == 10 * (len(res.wake) - W0)
    fresh = Traversal(GROW_CFG, len(NEW), pi0(), stage, probe).run()
    assert res.state.steps_used < fresh.state.steps_used
    assert events[0]["event"] == "stage_start" and events[0]["stage"] == W0  # no pi_0 probe again


def test_a_killed_continuation_resumes_its_own_state_not_the_parents(tmp_path):
    stage, probe = world(list(OLD.values()))
    parent = Traversal(GROW_CFG, len(OLD), pi0(), stage, probe, out_dir=tmp_path / "parent").run()
    targets = list(NEW.values())
    stage, probe = world(targets)
    full = Traversal(GROW_CFG, len(NEW), pi0(), stage, probe, start=grown(parent, list(OLD), list(NEW), targets)).run()

    def kill_after_one_grown_stage(ev):
        if ev["event"] == "stage_start" and ev["stage"] == len(parent.wake) + 1:
            raise Killed

    d = tmp_path / "grown"
    start = grown(parent, list(OLD), list(NEW), targets)
    with pytest.raises(Killed):
        Traversal(
            GROW_CFG, len(NEW), pi0(), stage, probe, out_dir=d, start=start, callback=kill_after_one_grown_stage
        ).run()
    # the directory holds the continuation's state: a start given again is ignored, the run resumes
    again = Traversal(GROW_CFG, len(NEW), pi0(), stage, probe, out_dir=d, start=start)
    assert len(again.state.wake) == len(parent.wake) + 1 and again.state.inherited == len(parent.wake)
    res = again.run()
    key = lambda r: [(n.parent, n.user, n.stage, n.steps) for n in r.wake]  # noqa: E731
    assert key(res) == key(full) and res.state.steps_used == full.state.steps_used


def test_continuing_a_wake_that_covers_everyone_runs_no_stage_and_a_departed_users_stages_stay():
    stage, probe = world(list(OLD.values()))
    parent = Traversal(GROW_CFG, len(OLD), pi0(), stage, probe).run()
    keep = ["a", "c"]  # b and d left; their stages stay in the wake, marked
    start = grown(parent, list(OLD), keep, [OLD[k] for k in keep])
    st = start[0]
    for n, p in zip(st.wake, parent.wake):
        if p.user is not None and list(OLD)[p.user] not in keep:
            assert n.user is None and n.info["user_gone"] == list(OLD)[p.user]
    assert st.uses == [parent.state.uses[0], parent.state.uses[2]]
    stage, probe = world([OLD[k] for k in keep])
    res = Traversal(GROW_CFG, len(keep), pi0(), stage, probe, start=start).run()
    assert res.state.stop_reason == "coverage" and len(res.wake) == len(parent.wake) and res.state.steps_used == 0
    assert res.state.stop_detail.endswith("after 0 grown stages")  # its own stages: the parent's ran before


def test_only_a_finished_wake_with_a_whole_table_can_be_continued(tmp_path):
    stage, probe = world(list(OLD.values()))

    def stop_at_stage_2(ev):
        if ev["event"] == "stage_start" and ev["stage"] == 2:
            raise Killed

    with pytest.raises(Killed):
        Traversal(GROW_CFG, len(OLD), pi0(), stage, probe, out_dir=tmp_path, callback=stop_at_stage_2).run()
    unfinished = Traversal(GROW_CFG, len(OLD), pi0(), stage, probe, out_dir=tmp_path)
    W = len(unfinished.state.wake)
    with pytest.raises(ValueError, match="finished"):
        grow_state(unfinished.state, list(OLD), list(OLD), np.zeros((W, 4)), np.zeros((W, 4)))
    done = unfinished.run()
    W = len(done.wake)
    with pytest.raises(ValueError, match="shape"):
        grow_state(done.state, list(OLD), list(NEW), np.zeros((W, 4)), np.zeros((W, 4)))
    with pytest.raises(ValueError, match="finite"):
        grow_state(done.state, list(OLD), list(OLD), np.full((W, 4), np.nan), np.zeros((W, 4)))
    with pytest.raises(ValueError, match="distinct"):
        grow_state(done.state, list(OLD), ["a", "a", "b", "c"], np.zeros((W, 4)), np.zeros((W, 4)))
    with pytest.raises(ValueError, match="user keys for a traversal of 4"):
        grow_state(done.state, ["a"], list(OLD), np.zeros((W, 4)), np.zeros((W, 4)))
    st = grow_state(done.state, list(OLD), list(OLD), np.zeros((W, 4)), np.zeros((W, 4)))
    with pytest.raises(ValueError, match="a start of 4 users"):
        Traversal(GROW_CFG, 5, pi0(), stage, probe, start=(st, done.policies))
    # the saved state keeps what it inherited
    again = TraversalState.from_dict(st.to_dict())
    assert (again.inherited, again.inherited_steps) == (W, done.state.steps_used)


# ---------------------------------------------------------------------- parallel rounds (TraversalConfig.parallel)
def test_select_round_of_one_is_select_next():
    st = state_from([[0.95, 0.7, 0.65, 0.3]], users=[None])
    from curripo_core.traversal import select_round

    assert [(s.user, s.start) for s in select_round(st, CFG)] == [(2, 0)]
    assert select_round(state_from([[0.1, 0.2]]), CFG) == []  # nobody admissible, on_empty "stop"


def test_select_round_picks_each_user_as_if_the_earlier_ones_were_covered():
    from curripo_core.traversal import select_round

    # admissible: 1 (.7), 2 (.65), 0 (.95); least covered first, then the next least, then the covered one
    st = state_from([[0.95, 0.7, 0.65, 0.3], [0.9, 0.75, 0.6, 0.2]], users=[None, 0], uses=[1, 0, 0, 0],
                    last_start=[0, None, None, None], last_stage=[1, None, None, None])  # fmt: skip
    picks = select_round(st, replace(CFG, parallel=3))
    assert [(s.user, s.start) for s in picks] == [(2, 0), (1, 1)]  # user 0 has no reuse trigger, 3 not admissible
    assert len({s.user for s in picks}) == len(picks)
    # a round stops where the imagined state would: the budget left covers two stages of 10
    assert len(select_round(replace(st, steps_used=980), replace(CFG, parallel=3))) == 2
    assert len(select_round(replace(st, steps_used=990), replace(CFG, parallel=3))) == 1


def test_select_round_never_starts_from_an_imagined_checkpoint():
    from curripo_core.traversal import select_round

    # user 1's column is 0 everywhere real: after user 0's imagined checkpoint (0 for user 1) the tie toward the
    # most recent would name it; the pick starts from the best real checkpoint instead
    cfg = replace(CFG, c_lo=0.0, parallel=2)
    picks = select_round(state_from([[0.5, 0.0], [0.4, 0.0]], users=[None, 1]), cfg)
    assert [(s.user, s.start) for s in picks] == [(1, 1), (0, 0)]


def test_a_round_takes_no_fallback_after_its_first_pick():
    """on_empty's fallback guesses a user when nobody is admissible; in the imagined state the others read 0 on the
    imagined checkpoints, so a later pick would be such a guess where one stage at a time might find the user
    admissible from the new checkpoint: the round ends instead. A round's first pick may be a fallback."""
    from curripo_core.traversal import select_round

    cfg = replace(CFG, c_lo=0.5, on_empty="closest", parallel=3)
    picks = select_round(state_from([[0.6, 0.2, 0.1]], users=[None]), cfg)
    assert [(s.user, s.fallback) for s in picks] == [(0, False)]
    picks = select_round(state_from([[0.3, 0.2, 0.1]], users=[None]), cfg)
    assert [(s.user, s.fallback) for s in picks] == [(0, True)]


def test_chain_refuses_parallel_rounds():
    with pytest.raises(ValueError, match="parallel must be 1 for Chain"):
        TraversalConfig(branch=False, parallel=2)
    with pytest.raises(ValueError, match="parallel must be in"):
        TraversalConfig(parallel=0)


def test_parallel_traversal_is_a_tree_in_rounds_within_budget_and_resumes(tmp_path):
    cfg = TraversalConfig(c_lo=0.6, c_stop=0.9, q=2, stage_steps=10, budget_steps=400, parallel=3)
    full = Traversal(cfg, len(TARGETS), pi0(), toy_stage, toy_probe).run()
    assert wake_is_tree(full.wake) and full.state.steps_used <= cfg.budget_steps
    rounds = [n.info["round"] for n in full.wake[1:]]
    assert rounds == sorted(rounds) and max(n.info["round_size"] for n in full.wake[1:]) > 1
    for r in set(rounds):  # a round's stages are distinct users, none started from a sibling of its round
        nodes = [n for n in full.wake[1:] if n.info["round"] == r]
        assert len({n.user for n in nodes}) == len(nodes)
        assert all(n.parent < nodes[0].index for n in nodes)
    # the same users are served as well as by one stage a round, in fewer rounds
    one = Traversal(replace(cfg, parallel=1), len(TARGETS), pi0(), toy_stage, toy_probe).run()
    assert np.all(full.coverage[:6] >= 0.9) and len(set(rounds)) < len(one.wake) - 1

    def kill_in_round_2(ev):
        if ev["event"] == "stage_start" and full.wake[ev["stage"]].info["round"] == 2:
            raise Killed

    d = tmp_path / "run"
    with pytest.raises(Killed):
        Traversal(cfg, len(TARGETS), pi0(), toy_stage, toy_probe, out_dir=d, callback=kill_in_round_2).run()
    resumed = Traversal(cfg, len(TARGETS), pi0(), toy_stage, toy_probe, out_dir=d).run()
    key = lambda r: [(n.parent, n.user, n.steps, n.info["round"]) for n in r.wake[1:]]  # noqa: E731
    assert key(resumed) == key(full) and resumed.state.comp == full.state.comp

    # killed inside a round, after its first stage ran and its checkpoint may be written, before the state is
    calls = []

    def dies_in_round_2(start, user, k, steps):
        calls.append(k)
        if full.wake[k].info["round"] == 2 and k != min(n.index for n in full.wake if n.info.get("round") == 2):
            raise Killed
        return toy_stage(start, user, k, steps)

    d2 = tmp_path / "mid-round"
    with pytest.raises(Killed):
        Traversal(cfg, len(TARGETS), pi0(), dies_in_round_2, toy_probe, out_dir=d2).run()
    mid = Traversal(cfg, len(TARGETS), pi0(), toy_stage, toy_probe, out_dir=d2)
    assert all(n.info["round"] < 2 for n in mid.state.wake[1:])  # the state is the round before's
    assert key(mid.run()) == key(full)
