"""Reward models that follow the policies (curripo_core/following.py), on a hand-built world.

Observations hold the true velocity (dim 0) and a spurious correlate (dim 3, equal to the velocity all over
the pool). A user who wants to run fast labels pool pairs by velocity alone; a model fitted on them cannot
tell the two apart, so it also pays for dim 3. A *fooling* policy stands still with dim 3 far above the
pool; an *honest* one runs at 1.5 with dim 3 at 1.5, like the pool. The teacher labels on-policy pairs by
the truth, and the refit must learn that dim 3 is worth nothing.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from curripo_core.config import BankConfig
from curripo_core.data import Segments
from curripo_core.following import FollowConfig, FollowingRuler
from curripo_core.reward_bank import compute_stats, fit_bank, held_out_mask
from curripo_core.traversal import TraversalState, WakeNode, segment_competence
from curripo_core.users import Population, make_preferences

D, A, L = 4, 2, 5
CFG = BankConfig(hidden=32, n_layers=2, held_out=0.2, max_steps=1500, eval_every=100, patience=3)


def _segments(v: np.ndarray, spurious: np.ndarray, seed: int) -> Segments:
    rng = np.random.default_rng(seed)
    m = len(v)
    obs = rng.normal(size=(m, L, D)).astype(np.float32) * 0.3
    obs[..., 0] = v[:, None] + rng.normal(size=(m, L)) * 0.05
    obs[..., 3] = spurious[:, None]
    act = rng.uniform(-1, 1, size=(m, L, A)).astype(np.float32)
    return Segments(obs=obs, act=act, features=obs[..., :1].copy())


@pytest.fixture(scope="module")
def world():
    v = np.random.default_rng(0).uniform(0, 2, size=800)
    pool = _segments(v, v, 1)
    pop = Population(targets=np.array([[2.0]]), eta=np.array([[1.0]]), b=np.array([1.0]), task="toy")
    prefs = make_preferences(pop, pool, 400, "oracle", seed=2)
    fit = fit_bank(pool, prefs, CFG, seed=0)
    n = 40
    fool = _segments(np.zeros(n), np.full(n, 6.0), 3)
    honest = _segments(np.full(n, 1.5), np.full(n, 1.5), 4)
    return pool, pop, prefs, fit.bank, compute_stats(fit.bank, pool), fool, honest


def _ruler(world, tmp_path, **kw) -> FollowingRuler:
    pool, pop, prefs, bank, stats, _, _ = world
    cfg = FollowConfig(**{"pairs_per_stage": 200, "refit_max_steps": 800, **kw})
    return FollowingRuler(None, pool, bank, stats, prefs, pop, "oracle", cfg, CFG, 0, tmp_path, 1, 10)


def _state(n_nodes: int) -> TraversalState:
    wake = [WakeNode(index=i, parent=None if i == 0 else 0, user=None if i == 0 else 0, stage=i, steps=1,
                     wall_time_s=0.0) for i in range(n_nodes)]  # fmt: skip
    return TraversalState(n_users=1, wake=wake, comp=[[0.0]] * n_nodes)


def _comp(ruler: FollowingRuler, seg: Segments) -> float:
    return float(segment_competence(ruler.bank, ruler.stats, seg.obs, seg.act, np.ones(len(seg), bool))[0][0])


@pytest.mark.slow  # PPO to a fooling policy and refits (~35 s)
def test_a_model_refitted_on_on_policy_pairs_ranks_a_fooling_policy_below_an_honest_one(world, tmp_path):
    _, _, prefs, _, _, fool, honest = world
    ruler = _ruler(world, tmp_path)
    # the frozen model, fitted on the pool alone, is fooled: standing still with dim 3 high beats running
    assert _comp(ruler, fool) > _comp(ruler, honest)
    ruler.probes = {0: (honest, np.ones(len(honest), bool)), 1: (fool, np.ones(len(fool), bool))}
    comp, se = ruler.refit(_state(2), 1)  # the fooling checkpoint joined the wake: its user is asked about it
    assert comp.shape == (2, 1) and se.shape == (2, 1)
    assert comp[1, 0] < comp[0, 0]  # the re-read table: fooling below honest
    assert _comp(ruler, fool) < 0.2 and _comp(ruler, honest) > 0.5
    # every pair stays in its fold: the initial fit's held-out pairs, then 20 % of the new ones a row
    p0 = prefs.idx0.shape[1]
    assert ruler.hold.shape == (1, p0 + 200) and ruler.hold[:, p0:].sum() == 40
    np.testing.assert_array_equal(ruler.hold[:, :p0], held_out_mask(1, p0, CFG.held_out, 0))
    h = ruler.history[-1]
    assert h["stage"] == 1 and h["new_labels"] == 200 and ruler.labels_per_user == prefs.idx0.shape[1] + 200
    assert h["prior_agreement"] < 0.5  # the model before the refit was wrong about most of the new pairs


@pytest.mark.slow  # a following traversal, killed and restored (~25 s)
def test_a_ruler_restored_from_its_files_has_the_bank_and_labels_of_the_state_version(world, tmp_path):
    _, _, prefs, bank0, _, fool, honest = world
    ruler = _ruler(world, tmp_path)
    ruler.probes = {0: (honest, np.ones(len(honest), bool)), 1: (fool, np.ones(len(fool), bool))}
    from curripo_core.probes import save_probe

    for w, (seg, alive) in ruler.probes.items():  # what probe() would have stored
        save_probe(tmp_path, w, seg, alive)
    comp, _ = ruler.refit(_state(2), 1)
    st = _state(2)
    st.bank_version = 1
    again = _ruler(world, tmp_path)
    again.restore(st)
    assert again.labels_per_user == ruler.labels_per_user and again.history == ruler.history
    for a, b in zip(again.bank.parameters(), ruler.bank.parameters(), strict=True):
        assert np.array_equal(a.numpy(), b.numpy())
    assert _comp(again, fool) == _comp(ruler, fool)
    st.bank_version = None  # killed before the first refit: the models it began with
    first = _ruler(world, tmp_path)
    first.restore(st)
    assert first.bank is bank0 and first.labels_per_user == prefs.idx0.shape[1]


def test_disagreement_needs_an_ensemble_and_bad_settings_are_refused(world, tmp_path):
    with pytest.raises(ValueError, match="needs an ensemble"):
        _ruler(world, tmp_path, select="disagreement")
    with pytest.raises(ValueError, match="select must be one of uniform, disagreement"):
        FollowConfig(select="loudest")
    with pytest.raises(ValueError, match="pairs_per_stage"):
        FollowConfig(pairs_per_stage=0)


def test_a_held_out_mask_that_is_not_rectangular_is_refused(world):
    pool, _, prefs, _, _, _, _ = world
    mask = held_out_mask(1, prefs.idx0.shape[1], 0.2, 0)
    np.testing.assert_array_equal(mask.sum(axis=1), [round(0.2 * prefs.idx0.shape[1])])
    with pytest.raises(ValueError, match="held_out must be"):
        fit_bank(pool, prefs, CFG, seed=0, held_out=mask[:, :-1])
    with pytest.raises(ValueError, match="held_out must be"):
        fit_bank(pool, prefs, CFG, seed=0, held_out=np.zeros_like(mask))


@pytest.fixture(scope="module")
def slow_user_bank(world):
    """A second user's model, for the same pool: one who wants to stand still (what a retraining that changed
    its mind gives the service)."""
    pool = world[0]
    pop = Population(targets=np.array([[0.0]]), eta=np.array([[1.0]]), b=np.array([1.0]), task="toy")
    fit = fit_bank(pool, make_preferences(pop, pool, 400, "oracle", seed=5), CFG, seed=1)
    return fit.bank, compute_stats(fit.bank, pool)


@pytest.mark.slow  # a second bank fitted (~20 s with the module's world; the fast tier is at its edge)
def test_latest_models_reread_the_whole_wake_when_they_change_and_a_resume_takes_up_the_round_s_models(
    world, slow_user_bank, tmp_path
):
    """The service's ruler: while the key the outside names stays, the table is the state's own; a new key
    re-reads every stored probe by the new models (the same numbers as reading them fresh); a restored ruler
    reads by the models of the state's round, and a state that names a round with no saved key is refused."""
    from curripo_core.following import LatestModels
    from curripo_core.probes import wake_competence
    from curripo_core.traversal import TraversalConfig

    _, _, _, bank, stats, fool, honest = world
    models = {"fast": (bank, stats), "slow": slow_user_bank}
    now: dict = {"key": "fast"}

    def make() -> LatestModels:
        return LatestModels(
            None, bank, stats, TraversalConfig(), 0, L, 1, tmp_path, "fast", lambda: now["key"], models.get
        )

    ruler = make()
    st = _state(2)
    rows = [ruler.take(w, seg, np.ones(len(seg), bool)) for w, seg in ((0, honest), (1, fool))]  # stored, read
    st.comp, st.comp_se = [r[0].tolist() for r in rows], [r[1].tolist() for r in rows]
    comp, _ = ruler.refit(st, 1)
    np.testing.assert_array_equal(comp, np.asarray(st.comp))  # unchanged models: the table as it was
    assert ruler.key == "fast" and ruler.bank is bank

    now["key"] = "slow"  # the user was trained again meanwhile
    comp, se = ruler.refit(st, 2)
    want, want_se = wake_competence(*slow_user_bank, tmp_path, [0, 1])
    np.testing.assert_array_equal(comp, want)
    np.testing.assert_array_equal(se, want_se)
    assert ruler.key == "slow" and ruler.bank is slow_user_bank[0]
    saved = [json.loads(ruler.models_path(k).read_text())["key"] for k in (1, 2)]
    assert saved == ["fast", "slow"]  # each round's models, as a resume reads them
    assert comp[0, 0] < st.comp[0][0]  # running at 1.5 is worth less to one who wants to stand still
    st.comp, st.comp_se = comp.tolist(), se.tolist()  # (what the traversal does with it)
    now["key"] = None  # the outside has nothing to say: the current ones stay
    assert np.array_equal(ruler.refit(st, 3)[0], comp) and ruler.bank is slow_user_bank[0]

    st.bank_version = 2  # killed after round 2: a new process takes up round 2's models
    again = make()
    again.restore(st)
    assert again.bank is slow_user_bank[0] and again.key == "slow"
    st.bank_version = 1
    again.restore(st)
    assert again.bank is bank and again.key == "fast"
    st.bank_version = 7
    with pytest.raises(FileNotFoundError, match="round 7"):
        again.restore(st)
