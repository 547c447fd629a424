"""legible.ray on a two-node Ray cluster (ray.cluster_utils.Cluster): one
replica per node, an episode routed across both, and a replica killed
mid-episode (ray.kill on its actor) losing nothing, client-carried or
kept by id."""

import time

import numpy as np
import pytest
import requests

import legible
from conftest import SET, post

PORT = 8001
BASE = f"http://127.0.0.1:{PORT}"


@pytest.fixture(scope="module")
def cluster():
    import ray
    from ray.cluster_utils import Cluster

    if ray.is_initialized():
        ray.shutdown()  # the session's one-node Ray, if an earlier module started it
    c = Cluster(initialize_head=True, head_node_args={"num_cpus": 1, "include_dashboard": False})
    c.add_node(num_cpus=1)
    ray.init(address=c.address, log_to_driver=False, configure_logging=False)
    c.wait_for_nodes()
    yield ray
    from ray import serve

    serve.shutdown()
    ray.shutdown()
    c.shutdown()


@pytest.fixture(scope="module")
def app(cluster):
    from ray import serve

    import legible.ray as lr

    serve.start(http_options={"host": "127.0.0.1", "port": PORT, "location": "HeadOnly"})
    # A whole CPU each, one CPU per node: one replica on each node.
    handle = serve.run(lr.build(str(SET), num_replicas=2, num_cpus=1.0, store_name="two-nodes"), name="legible", route_prefix="/")
    return handle


def replicas(handle, want=2, tries=100):
    seen = {}
    for _ in range(tries):
        try:
            st = handle.stats.remote().result(timeout_s=30)
        except Exception:  # noqa: BLE001 - a replica that just died
            time.sleep(0.5)
            continue
        seen[st["replica"]] = st
        if len(seen) >= want:
            break
    return seen


def step(http, body, tries=60):
    """One step, retried while a dead replica's requests fail (a client's
    retry: the step was not answered, so nothing was recorded)."""
    for _ in range(tries):
        try:
            code, j, h = post(http, BASE + "/v1/act", body)
        except requests.RequestException:
            code = None
        if code == 200:
            return j, h["x-legible-replica"]
        assert code is None or code >= 500, (code, j)
        time.sleep(0.5)
    raise AssertionError("no answer")


def test_one_replica_per_node(cluster, app):
    seen = replicas(app)
    assert len(seen) == 2
    assert len({s["node_id"] for s in seen.values()}) == 2, seen


def test_killed_replica_mid_episode_loses_nothing(cluster, app, states):
    s = legible.PolicySet.load(SET)
    ep = s.episode("far-right")
    eid, carried = f"kill-{time.time()}", {}
    before, after = set(), set()
    with requests.Session() as http:
        for t in range(40):
            if t == 20:
                # Kill the replica that served the episode so far (the
                # proxy prefers the replica on its own node).
                (victim,) = [v for v in replicas(app).values() if v["replica"] in before][:1]
                cluster.kill(cluster.get_actor(victim["actor_name"], namespace="serve"), no_restart=True)
            r = ep.step(states[t])
            body = {"state": states[t].tolist(), "policy": "far-right"}
            j1, rep1 = step(http, dict(body, episode=eid))
            j2, rep2 = step(http, dict(body, episode_state=carried))
            (before if t < 20 else after).update([rep1, rep2])
            for j in (j1, j2):
                assert j["action"] == r.actions, t
                np.testing.assert_array_equal(np.asarray(j["posterior"], np.float32), r.posterior)
            assert j1["episode"] == {"id": eid, "step": t + 1}, "never silently restarted"
            carried = j2["episode_state"]
    assert victim["replica"] not in after and after, (before, after)
    # Serve replaced the dead replica.
    deadline = time.time() + 60
    while time.time() < deadline:
        now = replicas(app, tries=20)
        if len(now) == 2 and victim["replica"] not in now:
            break
        time.sleep(1)
    assert len(now) == 2 and victim["replica"] not in now
