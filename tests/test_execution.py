"""The float32 semantics: bounds about the model as onnxruntime runs it, not only the exact network."""

import numpy as np
import onnx
import pytest
import torch
from onnx import TensorProto, helper

from crop_verify.bounds import BoundNet, alpha_crown, crown, ibp
from crop_verify.network import random_network
from crop_verify.onnx_io import load_onnx, network_to_onnx, onnx_runner
from crop_verify.properties import LinearConstraint, OutputRegion, Property
from crop_verify.verify import VerifyOptions, verify_property
from crop_verify.vnncomp import solve


def tie_model(path) -> None:
    """``y0 = x``, ``y1 = x + 1e-10`` as one float32 Gemm: in exact arithmetic y0 < y1 everywhere, in float32
    ``x + 1e-10`` rounds to ``x`` for x in [0.25, 0.75], a tie (unsafe for ``Y_0 >= Y_1``) at every point."""
    w = helper.make_tensor("W", TensorProto.FLOAT, (2, 1), [1.0, 1.0])
    b = helper.make_tensor("B", TensorProto.FLOAT, (2,), [0.0, 1e-10])
    node = helper.make_node("Gemm", ["X", "W", "B"], ["Y"], transB=1)
    graph = helper.make_graph([node], "tie", [helper.make_tensor_value_info("X", TensorProto.FLOAT, (None, 1))],
                              [helper.make_tensor_value_info("Y", TensorProto.FLOAT, (None, 2))], [w, b])
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)]), path)


def test_the_float32_tie_is_not_proved_safe_under_the_default_semantics(tmp_path):
    tie_model(tmp_path / "tie.onnx")
    x = np.linspace(0.25, 0.75, 2001)[:, None]
    y = np.asarray(onnx_runner(tmp_path / "tie.onnx")(x))
    assert (y[:, 0] >= y[:, 1]).all()  # onnxruntime: a tie at every point
    net = load_onnx(tmp_path / "tie.onnx")
    prop = Property("tie", (0.25,), (0.75,), unsafe=OutputRegion(((LinearConstraint((1.0, -1.0)),),)))
    exact = verify_property(net, prop, VerifyOptions(time_limit=5.0, semantics="float64"))
    assert exact.status == "exact" and exact.upper_pct == 0.0  # true of the real-valued network
    as_run = verify_property(net, prop, VerifyOptions(time_limit=0.5))  # never exact: it runs to its limit
    assert as_run.upper_pct > 0  # the default semantics does not claim 0
    (tmp_path / "tie.vnnlib").write_text("(declare-const X_0 Real)\n(declare-const Y_0 Real)\n"
                                         "(declare-const Y_1 Real)\n(assert (>= X_0 0.25))\n(assert (<= X_0 0.75))\n"
                                         "(assert (>= Y_0 Y_1))\n")
    answer = solve(tmp_path / "tie.onnx", tmp_path / "tie.vnnlib", 20.0)
    assert answer.result == "sat" and answer.y[0] >= answer.y[1]
    assert solve(tmp_path / "tie.onnx", tmp_path / "tie.vnnlib", 20.0, semantics="float64").result == "unsat"


@pytest.mark.slow
@pytest.mark.parametrize("seed", range(3))
def test_float32_bounds_hold_onnxruntimes_outputs_on_tiny_boxes(tmp_path, seed):
    """Boxes 1e-9 wide around random points: the float64 semantics' bounds are about the exact network and
    float32's deviation leaves them; the float32 semantics' contain what onnxruntime computes, at every point."""
    net = random_network((6, 32, 32, 4), seed=seed)
    path = tmp_path / "net.onnx"
    path.write_bytes(network_to_onnx(net).SerializeToString())
    run = onnx_runner(path)
    model = load_onnx(path)
    rng = np.random.default_rng(seed)
    outside = 0
    for _ in range(8 if seed == 0 else 20):  # the fast loop's case is shorter
        x = rng.uniform(-1, 1, 6).astype(np.float32).astype(np.float64)
        y = np.asarray(run(x[None]), dtype=np.float64)[0]
        for semantics in ("float32", "float64"):
            bnet = BoundNet.from_network(model, x, x + 1e-9, semantics=semantics)
            lo, hi = torch.zeros(1, bnet.input_size, dtype=torch.float64), torch.ones(1, bnet.input_size,
                                                                                      dtype=torch.float64)
            for bound in (ibp(bnet, lo, hi), crown(bnet, lo, hi)):
                inside = bool(((bound.lower[0].numpy() <= y) & (y <= bound.upper[0].numpy())).all())
                if semantics == "float32":
                    assert inside
                else:
                    outside += not inside
    assert outside > 0  # float32 rounding is visible: the float64 bounds alone would not cover it


def test_per_box_drift_holds_onnxruntimes_outputs_on_small_boxes(tmp_path):
    """Boxes of side 1e-6 and 1e-3 inside a wide root box: the drift is taken from each box's own bounds (far smaller
    than the root's magnitudes), and every rule's float32 bounds still contain what onnxruntime computes."""
    net = random_network((5, 24, 24, 24, 3), seed=7, scale=2.0)
    path = tmp_path / "net.onnx"
    path.write_bytes(network_to_onnx(net).SerializeToString())
    run, model = onnx_runner(path), load_onnx(path)
    bnet = BoundNet.from_network(model, -np.full(5, 4.0), np.full(5, 4.0), semantics="float32")
    rng = np.random.default_rng(0)
    for side in (1e-6, 1e-3):
        lo = torch.from_numpy(rng.uniform(0, 1 - side, (16, 5)))
        hi = lo + side
        u = lo[:, None] + (hi - lo)[:, None] * torch.from_numpy(rng.random((16, 200, 5)))
        x = bnet.to_input(u.reshape(-1, 5).numpy()).astype(np.float32).astype(np.float64).reshape(16, 200, 5)
        box_lo, box_hi = bnet.to_input(lo.numpy())[:, None], bnet.to_input(hi.numpy())[:, None]
        inside = ((x >= box_lo) & (x <= box_hi)).all(-1)  # float32 points still in their box
        assert inside.mean() > 0.5
        y = np.asarray(run(x.reshape(-1, 5)), dtype=np.float64).reshape(16, 200, 3)
        with torch.inference_mode():
            for bound in (ibp(bnet, lo, hi), crown(bnet, lo, hi), alpha_crown(bnet, lo, hi, iterations=3)):
                low, high = bound.lower[:, None].numpy(), bound.upper[:, None].numpy()
                assert (((y >= low) & (y <= high)).all(-1) | ~inside).all()


def test_the_loader_charges_every_operation_of_the_graph(tmp_path):
    """A normalisation (Sub, Div) before the first Gemm: its float32 roundings are in the first layer's error."""
    x = helper.make_tensor_value_info("X", TensorProto.FLOAT, (1, 3))
    nodes = [helper.make_node("Sub", ["X", "M"], ["S"]), helper.make_node("Div", ["S", "R"], ["N"]),
             helper.make_node("Gemm", ["N", "W", "B"], ["Y"], transB=1)]
    inits = [helper.make_tensor("M", TensorProto.FLOAT, (3,), [1000.0, -2.0, 0.5]),
             helper.make_tensor("R", TensorProto.FLOAT, (3,), [3.0, 7.0, 0.1]),
             helper.make_tensor("W", TensorProto.FLOAT, (2, 3), [1.0, -2.0, 0.5, 0.25, 3.0, -1.0]),
             helper.make_tensor("B", TensorProto.FLOAT, (2,), [0.1, -0.2])]
    graph = helper.make_graph(nodes, "norm", [x], [helper.make_tensor_value_info("Y", TensorProto.FLOAT, (1, 2))],
                              inits)
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)]), tmp_path / "norm.onnx")
    plain = random_network((3, 2))
    with_norm = load_onnx(tmp_path / "norm.onnx")
    (E, e), = with_norm.execution_error
    (E0, e0), = plain.float32_error()
    assert (E > 0).all() and (e > 0).all()
    rng = np.random.default_rng(0)
    xs = rng.uniform(990, 1010, (2000, 3)).astype(np.float32).astype(np.float64)
    got = np.asarray(onnx_runner(tmp_path / "norm.onnx")(xs), dtype=np.float64)
    drift = np.abs(got - with_norm.forward(xs))
    assert (drift <= np.abs(xs) @ E.T + e).all()  # the bound holds on what onnxruntime computes
    assert drift.max() > 0 and E0.shape == E.shape
