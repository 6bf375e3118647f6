"""A served policy as an ONNX model a robot can run without our server: observation (batch, obs_dim) float64 ->
action (batch, act_dim) float32, the deterministic action of ``policy.ServedPolicy`` (its mean), with the
observation normaliser folded in: z = clip((obs - shift) * scale, -c, c) in float64, then the actor's two tanh
layers and its linear head in float32, then the [-1, 1] action box, operation for operation as ``ServedPolicy``
computes them, so onnxruntime's actions equal ``/act``'s (tested to 1e-5). Two more outputs, ``mean`` (batch,
act_dim) before the box and the constant ``std`` (act_dim,), let a robot sample the stochastic policy that the
experiments evaluate (curripo_client's ``act(obs, rng, deterministic=False)``)."""

from __future__ import annotations

import numpy as np

from .policy import ActorCritic, ServedPolicy

__all__ = ["OPSET", "policy_onnx"]

OPSET = 17
"""The ONNX opset the model declares (Clip with min/max inputs, MatMul, Tanh, Cast: all in opset 13 and later)."""


def policy_onnx(policy: ActorCritic | ServedPolicy, name: str = "curripo-policy") -> bytes:
    """The serialised ONNX model of ``policy``'s deterministic action (see the module docstring)."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    sp = policy if isinstance(policy, ServedPolicy) else ServedPolicy(policy)
    w1, b1, w2, b2, w3, b3 = sp.w
    clip = float(sp.clip) if np.isfinite(sp.clip) else float(np.finfo(np.float64).max)
    inits = [
        numpy_helper.from_array(np.asarray(sp.shift, np.float64), "shift"),
        numpy_helper.from_array(np.asarray(sp.scale, np.float64), "scale"),
        numpy_helper.from_array(np.array(-clip, np.float64), "clip_lo"),
        numpy_helper.from_array(np.array(clip, np.float64), "clip_hi"),
        numpy_helper.from_array(np.array(-1.0, np.float32), "act_lo"),
        numpy_helper.from_array(np.array(1.0, np.float32), "act_hi"),
        numpy_helper.from_array(np.asarray(sp.std, np.float32), "std_value"),
        *(numpy_helper.from_array(np.asarray(a, np.float32), n) for a, n in
          zip((w1, b1, w2, b2, w3, b3), ("w1", "b1", "w2", "b2", "w3", "b3"))),
    ]  # fmt: skip
    n = helper.make_node
    nodes = [
        n("Sub", ["observation", "shift"], ["centred"]),
        n("Mul", ["centred", "scale"], ["scaled"]),
        n("Clip", ["scaled", "clip_lo", "clip_hi"], ["z64"]),
        n("Cast", ["z64"], ["z"], to=TensorProto.FLOAT),
        n("MatMul", ["z", "w1"], ["a1"]),
        n("Add", ["a1", "b1"], ["p1"]),
        n("Tanh", ["p1"], ["h1"]),
        n("MatMul", ["h1", "w2"], ["a2"]),
        n("Add", ["a2", "b2"], ["p2"]),
        n("Tanh", ["p2"], ["h2"]),
        n("MatMul", ["h2", "w3"], ["a3"]),
        n("Add", ["a3", "b3"], ["mean"]),
        n("Clip", ["mean", "act_lo", "act_hi"], ["action"]),
        n("Identity", ["std_value"], ["std"]),
    ]
    graph = helper.make_graph(
        nodes,
        name,
        [helper.make_tensor_value_info("observation", TensorProto.DOUBLE, ["batch", sp.obs_dim])],
        [
            helper.make_tensor_value_info("action", TensorProto.FLOAT, ["batch", sp.act_dim]),
            helper.make_tensor_value_info("mean", TensorProto.FLOAT, ["batch", sp.act_dim]),
            helper.make_tensor_value_info("std", TensorProto.FLOAT, [sp.act_dim]),
        ],
        inits,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)], producer_name="curripo")
    model.ir_version = 8  # readable by onnxruntime 1.10 and later
    onnx.checker.check_model(model)
    return model.SerializeToString()
