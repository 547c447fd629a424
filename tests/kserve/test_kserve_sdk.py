"""The KServe Python SDK's own Open Inference Protocol clients
(`kserve.InferenceRESTClient` with `RESTConfig(protocol="v2")`, and
`kserve.InferenceGRPCClient`), in their default modes, against `legible
serve`: health, inference with JSON and binary tensors, state-only
requests, Triton sequences over gRPC parameters, and errors. Every answer
is checked against the same state through `/v1/act`."""

import asyncio
import json
import urllib.request

import numpy as np
import pytest
from kserve import InferenceGRPCClient, InferenceRESTClient, InferInput, InferRequest, RESTConfig

MODEL = "cartpole-targets"
POLICIES = ["far-left", "left", "right", "far-right"]
STATES = np.array([[0.01, -0.02, 0.03, 0.04], [0.1, 0.5, -0.05, -0.4], [-0.3, 0.0, 0.02, 0.1]], dtype=np.float32)


def run(coro):
    return asyncio.run(coro)


def request(states, policies=None, binary=False, parameters=None):
    s = InferInput("state", list(states.shape), "FP32")
    s.set_data_from_numpy(states, binary_data=binary)
    inputs = [s]
    if policies is not None:
        p = InferInput("policy", [len(policies)], "BYTES")
        p.set_data_from_numpy(np.array(policies, dtype=np.object_), binary_data=binary)
        inputs.append(p)
    return InferRequest(model_name=MODEL, infer_inputs=inputs, parameters=parameters)


def outputs(response):
    return {o.name: o.as_numpy() for o in response.outputs}


def act(served, state, policy):
    body = json.dumps({"state": [float(x) for x in state], "policy": policy}).encode()
    req = urllib.request.Request(f"http://{served.http}/v1/act", data=body, headers={"content-type": "application/json"})
    with urllib.request.urlopen(req) as r:
        return json.load(r)


async def rest(served, *requests):
    client = InferenceRESTClient(RESTConfig(protocol="v2"))
    try:
        return [await client.infer(f"http://{served.http}", r, model_name=MODEL) for r in requests]
    finally:
        await client.close()


async def grpc(served, *requests):
    client = InferenceGRPCClient(served.grpc)
    try:
        return [await client.infer(r) for r in requests]
    finally:
        await client.close()


def check_against_act(served, out, policies):
    for i, policy in enumerate(policies):
        want = act(served, STATES[i], policy)
        assert out["action"][i] == want["action"]
        assert out["greedy_action"][i] == want["greedy_action"]
        np.testing.assert_allclose(out["posterior"][i], want["posterior"], rtol=1e-6)
    assert out["q_values"].shape == (len(policies), len(POLICIES), 2)


def test_health_over_both_protocols(cartpole):
    async def go():
        client = InferenceRESTClient(RESTConfig(protocol="v2"))
        base = f"http://{cartpole.http}"
        try:
            got = [await client.is_server_live(base), await client.is_server_ready(base), await client.is_model_ready(base, MODEL)]
        finally:
            await client.close()
        g = InferenceGRPCClient(cartpole.grpc)
        try:
            got += [await g.is_server_live(), await g.is_server_ready(), await g.is_model_ready(MODEL)]
        finally:
            await g.close()
        return got

    assert run(go()) == [True] * 6


def test_rest_infer_json_and_binary_agree_with_v1_act(cartpole):
    policies = ["left", "right", "far-left"]
    json_reply, binary_reply = run(rest(cartpole, request(STATES, policies), request(STATES, policies, binary=True)))
    a, b = outputs(json_reply), outputs(binary_reply)
    assert set(a) == {"q_values", "action", "greedy_action", "posterior", "legibility"}
    for name in a:
        np.testing.assert_array_equal(a[name], b[name])
    check_against_act(cartpole, a, policies)


def test_grpc_infer_agrees_with_rest(cartpole):
    policies = ["far-right", "left", "right"]
    (over_grpc,) = run(grpc(cartpole, request(STATES, policies)))
    (over_rest,) = run(rest(cartpole, request(STATES, policies)))
    g, r = outputs(over_grpc), outputs(over_rest)
    assert set(g) == set(r)
    for name in g:
        np.testing.assert_array_equal(g[name], r[name])
    check_against_act(cartpole, g, policies)


def test_state_only_request_answers_every_policy(cartpole):
    (reply,) = run(rest(cartpole, request(STATES)))
    out = outputs(reply)
    assert set(out) == {"q_values", "greedy_actions", "posteriors"}
    assert out["q_values"].shape == (3, 4, 2)
    np.testing.assert_array_equal(out["greedy_actions"], out["q_values"].argmax(axis=2))
    # posteriors [B, A, C]: a distribution over the policies per action.
    np.testing.assert_allclose(out["posteriors"].sum(axis=2), 1.0, rtol=1e-5)


def test_grpc_sequence_parameters_carry_the_belief(cartpole):
    one = STATES[:1]
    steps = [
        request(one, ["left"], parameters={"sequence_id": 7001, "sequence_start": True}),
        request(one, ["left"], parameters={"sequence_id": 7001}),
        request(one, ["left"], parameters={"sequence_id": 7001, "sequence_end": True}),
    ]
    replies = run(grpc(cartpole, *steps))
    posts = [outputs(r)["posterior"][0] for r in replies]
    alone = np.array(act(cartpole, STATES[0], "left")["posterior"])
    # The first step starts from the uniform prior, as a lone request does;
    # later steps start from the belief the earlier ones left.
    np.testing.assert_allclose(posts[0], alone, rtol=1e-6)
    assert not np.allclose(posts[1], posts[0])
    assert posts[2][1] > posts[1][1] > posts[0][1]
    # After the end, a step without START is refused (Triton's rule).
    with pytest.raises(Exception, match="START"):
        run(grpc(cartpole, request(one, ["left"], parameters={"sequence_id": 7001})))


def test_errors_name_what_is_wrong(cartpole):
    with pytest.raises(Exception, match="no-such-policy"):
        run(rest(cartpole, request(STATES[:1], ["no-such-policy"])))
    with pytest.raises(Exception, match="no-such-policy"):
        run(grpc(cartpole, request(STATES[:1], ["no-such-policy"])))
    bad = InferInput("state", [1, 3], "FP32")
    bad.set_data_from_numpy(np.zeros((1, 3), dtype=np.float32), binary_data=False)
    with pytest.raises(Exception, match="state"):
        run(rest(cartpole, InferRequest(model_name=MODEL, infer_inputs=[bad])))
