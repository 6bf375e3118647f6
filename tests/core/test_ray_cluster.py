"""Two Ray nodes on this machine (ray.cluster_utils.Cluster: a head without CPUs and a second node of 2 CPUs):
a traversal joins the cluster by its address, its stages run on the second node, and its wake is the one
this process computes."""

import sys

import numpy as np
import pytest

from curripo_core.compute import LocalCompute, RayCompute
from curripo_core.config import BankConfig, PPOConfig

pytestmark = [pytest.mark.slow, pytest.mark.xdist_group("ray")]  # (~40 s: two nodes start, two traversals)


@pytest.fixture(scope="module")
def cluster():
    import ray
    import ray.cloudpickle
    from ray.cluster_utils import Cluster

    if ray.is_initialized():
        ray.shutdown()
    c = Cluster(
        initialize_head=True,
        head_node_args={"num_cpus": 0, "object_store_memory": 100 * 1024**2, "include_dashboard": False},
    )
    worker = c.add_node(num_cpus=2, resources={"stage_node": 2}, object_store_memory=100 * 1024**2)
    c.wait_for_nodes()
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    yield c, worker.node_id
    ray.shutdown()
    c.shutdown()


def test_a_traversal_on_a_two_node_cluster_runs_its_stages_on_the_second_node(cluster, tmp_path):
    from curripo_core.pipeline import population_for
    from curripo_core.pool import build_pool
    from curripo_core.reward_bank import compute_stats, fit_bank
    from curripo_core.traversal import TraversalConfig, build_traversal
    from curripo_core.users import make_preferences

    c, second = cluster
    pool = build_pool("hc-1d", "tiny", tmp_path / "data")
    pop = population_for(pool, 3, seed=0)
    fit = fit_bank(pool.segments, make_preferences(pop, pool.segments, 400, "oracle", 0), BankConfig(max_steps=300), 0)
    stats = compute_stats(fit.bank, pool.segments)
    cfg = TraversalConfig(c_lo=0.0, stage_steps=512, budget_steps=1536, probe_episodes=2, probe_steps=100, parallel=2)
    remote = RayCompute(address=c.address, resources={"stage_node": 1})
    wakes = {}
    for name, compute in (("cluster", remote), ("here", LocalCompute())):
        res = build_traversal(
            pool.task, fit.bank, stats, cfg, PPOConfig(n_steps=64), 0, pool.segments.length, compute=compute
        ).run()
        wakes[name] = res
    assert remote.nodes and set(remote.nodes) == {second}  # the head has no CPU: every stage ran on the second node
    a, b = wakes["cluster"], wakes["here"]
    assert [(n.parent, n.user) for n in a.wake] == [(n.parent, n.user) for n in b.wake]
    assert all(np.array_equal(p.theta, q.theta) for p, q in zip(a.policies, b.policies, strict=True))
