import os

import numpy as np
import onnx
import pytest
import torch
from onnx import TensorProto, helper, numpy_helper

from crop_verify import onnx_io
from crop_verify.network import Network, random_network
from crop_verify.onnx_io import OnnxError, check_against_onnxruntime, export_onnx, load_onnx, run_onnxruntime

N_IN, N_OUT = 5, 3


def _const(name, value, dtype=np.float32):
    return numpy_helper.from_array(np.asarray(value, dtype=dtype), name)


def _save(tmp_path, nodes, inits, dims, opset=13, init_as_inputs=False, name="m.onnx"):
    inputs = [helper.make_tensor_value_info("x", TensorProto.FLOAT, dims)]
    if init_as_inputs:
        inputs += [helper.make_tensor_value_info(t.name, t.data_type, list(t.dims)) for t in inits]
    out = helper.make_tensor_value_info("y", TensorProto.FLOAT, None)
    graph = helper.make_graph(nodes, "g", inputs, [out], inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", opset)])
    model.ir_version = 7 if opset < 15 else 8
    path = tmp_path / name
    onnx.save(model, str(path))
    return path


def _mlp(seed=0):
    net = random_network([N_IN, 8, 7, N_OUT], seed=seed)
    return net, [w.astype(np.float32) for w in net.weights], [b.astype(np.float32) for b in net.biases]


def _points(k=40, seed=1):
    return np.random.default_rng(seed).uniform(-1, 1, size=(k, N_IN)).astype(np.float32).astype(np.float64)


def _agrees(path, reference):
    net = load_onnx(path)
    x = _points()
    model = onnx.load(str(path))
    np.testing.assert_allclose(net.forward(x), run_onnxruntime(model, x), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(net.forward(x), reference(x), rtol=1e-5, atol=1e-5)
    assert check_against_onnxruntime(path, net, -np.ones((2, N_IN)), np.ones((2, N_IN)), points=20) < 1e-4
    return net


def test_opset8_matmul_add_fixed_batch(tmp_path):
    ref, ws, bs = _mlp()
    nodes, inits, cur = [], [], "x"
    for i, (w, b) in enumerate(zip(ws, bs)):
        inits += [_const(f"W{i}", w.T), _const(f"b{i}", b)]
        nodes += [helper.make_node("MatMul", [cur, f"W{i}"], [f"m{i}"]),
                  helper.make_node("Add", [f"m{i}", f"b{i}"], ["y" if i == 2 else f"a{i}"])]
        if i < 2:
            nodes.append(helper.make_node("Relu", [f"a{i}"], [f"h{i}"]))
            cur = f"h{i}"
    path = _save(tmp_path, nodes, inits, [1, N_IN], opset=8)
    net = _agrees(path, ref.forward)
    assert net.layer_sizes == (N_IN, 8, 7, N_OUT)


def test_gemm_trans_b_alpha_beta_dynamic_batch(tmp_path):
    ref, ws, bs = _mlp(seed=2)
    nodes, inits, cur = [], [], "x"
    for i, (w, b) in enumerate(zip(ws, bs)):
        inits += [_const(f"W{i}", w / 2), _const(f"b{i}", b / 4)]
        nodes.append(helper.make_node("Gemm", [cur, f"W{i}", f"b{i}"], ["y" if i == 2 else f"z{i}"],
                                      transB=1, alpha=2.0, beta=4.0))
        if i < 2:
            nodes.append(helper.make_node("Relu", [f"z{i}"], [f"h{i}"]))
            cur = f"h{i}"
    _agrees(_save(tmp_path, nodes, inits, ["batch", N_IN]), ref.forward)


def test_gemm_trans_a_after_reshape_to_column(tmp_path):
    w = np.random.default_rng(3).normal(size=(N_IN, N_OUT)).astype(np.float32)
    nodes = [helper.make_node("Reshape", ["x", "col"], ["c"]),
             helper.make_node("Gemm", ["c", "W"], ["y"], transA=1)]
    inits = [_const("col", [N_IN, 1], np.int64), _const("W", w)]
    _agrees(_save(tmp_path, nodes, inits, [1, N_IN]), lambda x: x @ w.astype(np.float64))


def test_sub_div_normalisation_is_folded(tmp_path):
    ref, ws, bs = _mlp(seed=4)
    mean = np.linspace(-0.5, 0.5, N_IN).astype(np.float32)
    std = np.linspace(0.5, 2.0, N_IN).astype(np.float32)
    nodes = [helper.make_node("Sub", ["x", "mean"], ["s"]), helper.make_node("Div", ["s", "std"], ["d"]),
             helper.make_node("Gemm", ["d", "W0", "b0"], ["z0"], transB=1), helper.make_node("Relu", ["z0"], ["h0"]),
             helper.make_node("Gemm", ["h0", "W1", "b1"], ["z1"], transB=1), helper.make_node("Relu", ["z1"], ["h1"]),
             helper.make_node("Gemm", ["h1", "W2", "b2"], ["y"], transB=1)]
    inits = [_const("mean", mean), _const("std", std)]
    inits += [_const(f"W{i}", w) for i, w in enumerate(ws)] + [_const(f"b{i}", b) for i, b in enumerate(bs)]
    net = _agrees(_save(tmp_path, nodes, inits, [1, N_IN]), lambda x: ref.forward((x - mean) / std))
    assert len(net.weights) == 3


def test_flatten_first_four_d_input_initializers_in_inputs_softmax(tmp_path):
    ref, ws, bs = _mlp(seed=5)
    nodes = [helper.make_node("Flatten", ["x"], ["f"]),
             helper.make_node("MatMul", ["f", "W0"], ["m0"]), helper.make_node("Add", ["m0", "b0"], ["a0"]),
             helper.make_node("Relu", ["a0"], ["h0"]),
             helper.make_node("MatMul", ["h0", "W1"], ["m1"]), helper.make_node("Add", ["m1", "b1"], ["a1"]),
             helper.make_node("Relu", ["a1"], ["h1"]),
             helper.make_node("MatMul", ["h1", "W2"], ["m2"]), helper.make_node("Add", ["m2", "b2"], ["logits"]),
             helper.make_node("Softmax", ["logits"], ["y"], axis=1)]
    inits = [_const(f"W{i}", w.T) for i, w in enumerate(ws)] + [_const(f"b{i}", b) for i, b in enumerate(bs)]
    path = _save(tmp_path, nodes, inits, [1, 1, 1, N_IN], opset=8, init_as_inputs=True)
    net = load_onnx(path)
    x = _points()
    np.testing.assert_allclose(net.forward(x), ref.forward(x), rtol=1e-5, atol=1e-5)
    probs = run_onnxruntime(onnx.load(str(path)), x)
    assert np.array_equal(probs.argmax(1), net.forward(x).argmax(1))
    assert np.array_equal(probs.argmin(1), net.forward(x).argmin(1))
    assert check_against_onnxruntime(path, net, -np.ones(N_IN), np.ones(N_IN), points=20) < 1e-4


def test_shape_nodes_constants_and_arithmetic(tmp_path):
    w = np.random.default_rng(6).normal(size=(N_OUT, N_IN)).astype(np.float32)
    nodes = [helper.make_node("Constant", [], ["scale"], value=_const("v", np.full(N_IN, 3.0))),
             helper.make_node("Unsqueeze", ["x", "ax"], ["u"]), helper.make_node("Squeeze", ["u", "ax"], ["s"]),
             helper.make_node("Identity", ["s"], ["i"]), helper.make_node("Mul", ["scale", "i"], ["m"]),
             helper.make_node("Sub", ["one", "m"], ["neg"]), helper.make_node("Add", ["neg", "i"], ["sum"]),
             helper.make_node("Reshape", ["sum", "vec"], ["r"]), helper.make_node("Relu", ["r"], ["h"]),
             helper.make_node("Gemm", ["h", "W"], ["y"], transB=1)]
    inits = [_const("ax", [0], np.int64), _const("one", 1.0), _const("vec", [1, -1], np.int64), _const("W", w)]
    path = _save(tmp_path, nodes, inits, [1, N_IN])
    _agrees(path, lambda x: np.maximum(1.0 - 2.0 * x, 0.0) @ w.T.astype(np.float64))


def test_exporter_shape_arithmetic_view_batch_minus_one(tmp_path):
    w = np.random.default_rng(8).normal(size=(N_OUT, N_IN)).astype(np.float32)
    nodes = [helper.make_node("Shape", ["x"], ["shape"]),
             helper.make_node("Constant", [], ["zero"], value=_const("z", 0, np.int64)),
             helper.make_node("Gather", ["shape", "zero"], ["batch"], axis=0),
             helper.make_node("Unsqueeze", ["batch", "axes"], ["batch1"]),
             helper.make_node("Concat", ["batch1", "minus_one"], ["target"], axis=0),
             helper.make_node("Cast", ["target"], ["target64"], to=TensorProto.INT64),
             helper.make_node("Cast", ["x"], ["xf"], to=TensorProto.FLOAT),
             helper.make_node("Reshape", ["xf", "target64"], ["flat"]),
             helper.make_node("Gemm", ["flat", "W"], ["y"], transB=1)]
    inits = [_const("axes", [0], np.int64), _const("minus_one", [-1], np.int64), _const("W", w)]
    _agrees(_save(tmp_path, nodes, inits, ["batch", 1, N_IN]), lambda x: x @ w.T.astype(np.float64))


def test_inference_batch_norm_and_dropout(tmp_path):
    rng = np.random.default_rng(9)
    w = rng.normal(size=(N_OUT, N_IN)).astype(np.float32)
    scale, bias, mean = (rng.normal(size=N_IN).astype(np.float32) for _ in range(3))
    var = rng.uniform(0.5, 2.0, size=N_IN).astype(np.float32)
    nodes = [helper.make_node("BatchNormalization", ["x", "s", "b", "m", "v"], ["n"], epsilon=1e-3),
             helper.make_node("Dropout", ["n"], ["d"]), helper.make_node("Gemm", ["d", "W"], ["y"], transB=1)]
    inits = [_const("s", scale), _const("b", bias), _const("m", mean), _const("v", var), _const("W", w)]

    def reference(x):
        return ((x - mean) / np.sqrt(var.astype(np.float64) + 1e-3) * scale + bias) @ w.T.astype(np.float64)

    _agrees(_save(tmp_path, nodes, inits, ["batch", N_IN]), reference)


@pytest.mark.parametrize("op", ["Elu", "LeakyRelu"])
def test_unsupported_op_names_op_and_node(tmp_path, op):
    nodes = [helper.make_node(op, ["x"], ["t"], name="squash"), helper.make_node("Gemm", ["t", "W"], ["y"])]
    path = _save(tmp_path, nodes, [_const("W", np.ones((N_IN, N_OUT)))], [1, N_IN])
    with pytest.raises(OnnxError, match=f"unsupported op {op} in node 'squash'"):
        load_onnx(path)


def test_input_dependent_weights_and_nonlinear_arithmetic_are_refused(tmp_path):
    path = _save(tmp_path, [helper.make_node("Mul", ["x", "x"], ["y"], name="square")], [], [1, N_IN])
    with pytest.raises(OnnxError, match="Mul of two input-dependent"):
        load_onnx(path)
    path = _save(tmp_path, [helper.make_node("Div", ["one", "x"], ["y"])], [_const("one", 1.0)], [1, N_IN])
    with pytest.raises(OnnxError, match="Div of a constant"):
        load_onnx(path)


def test_arithmetic_checks_shapes_before_it_computes(tmp_path):
    path = _save(tmp_path, [helper.make_node("Sub", ["x", "k"], ["y"], name="shift")], [_const("k", np.ones(3))],
                 [1, N_IN])
    with pytest.raises(OnnxError, match=r"node 'shift' \(Sub\): shapes \(1, 5\) and \(3,\) do not broadcast"):
        load_onnx(path)
    nodes = [helper.make_node("Sub", ["a", "k"], ["c"], name="consts"), helper.make_node("Add", ["x", "c"], ["y"])]
    path = _save(tmp_path, nodes, [_const("a", np.ones(2)), _const("k", np.ones(3))], [1, N_IN])
    with pytest.raises(OnnxError, match=r"node 'consts' \(Sub\): shapes \(2,\) and \(3,\) do not broadcast"):
        load_onnx(path)


def _external_model(tmp_path, location):
    w = _const("W", np.ones((N_IN, N_OUT)))
    w.data_location = TensorProto.EXTERNAL
    entry = w.external_data.add()
    entry.key, entry.value = "location", location
    w.ClearField("raw_data")
    return _save(tmp_path, [helper.make_node("MatMul", ["x", "W"], ["y"])], [w], [1, N_IN])


@pytest.mark.parametrize("location", ["../outside.bin", "/etc/passwd", "sub/../../outside.bin", "link.bin"])
def test_external_data_outside_the_folder_is_refused(tmp_path, location):
    (tmp_path / "outside.bin").write_bytes(np.ones((N_IN, N_OUT), np.float32).tobytes())
    model_dir = tmp_path / "model"
    model_dir.mkdir()
    os.symlink(tmp_path / "outside.bin", model_dir / "link.bin")
    path = _external_model(model_dir, location)
    with pytest.raises(OnnxError, match="external data"):
        load_onnx(path)
    with pytest.raises(OnnxError, match="external data"):
        check_against_onnxruntime(path, random_network([N_IN, N_OUT]), np.zeros(N_IN), np.ones(N_IN))


def test_external_data_inside_the_folder_is_read(tmp_path):
    w = np.arange(N_IN * N_OUT, dtype=np.float32).reshape(N_IN, N_OUT)
    (tmp_path / "weights.bin").write_bytes(w.tobytes())
    net = load_onnx(_external_model(tmp_path, "weights.bin"))
    np.testing.assert_array_equal(net.weights[0], w.T)


def test_not_onnx_and_missing_file(tmp_path):
    (tmp_path / "bad.onnx").write_text("hello")
    with pytest.raises(OnnxError, match="not a readable ONNX model"):
        load_onnx(tmp_path / "bad.onnx")
    with pytest.raises(OnnxError, match="no such file"):
        load_onnx(tmp_path / "none.onnx")


def test_check_refuses_a_different_network(tmp_path):
    ref, ws, bs = _mlp(seed=7)
    path = tmp_path / "p.onnx"
    export_onnx(ref.to_torch(torch.float32), path, N_IN)
    other = Network(ref.weights, (*ref.biases[:-1], ref.biases[-1] + 0.01))
    with pytest.raises(OnnxError, match="disagrees with onnxruntime"):
        check_against_onnxruntime(path, other, -np.ones(N_IN), np.ones(N_IN))


def test_export_roundtrip_dynamic_batch(tmp_path):
    torch.manual_seed(0)
    module = torch.nn.Sequential(torch.nn.Linear(N_IN, 16), torch.nn.ReLU(), torch.nn.Linear(16, N_OUT))
    path = tmp_path / "out" / "policy.onnx"
    export_onnx(module, path, N_IN)
    model = onnx.load(str(path))
    assert model.graph.input[0].name == "obs" and model.graph.output[0].name == "logits"
    assert model.graph.input[0].type.tensor_type.shape.dim[0].dim_param == "batch"
    x = _points()
    with torch.no_grad():
        expected = module(torch.tensor(x, dtype=torch.float32)).double().numpy()
    np.testing.assert_allclose(load_onnx(path).forward(x), expected, rtol=1e-5, atol=1e-5)
    assert [p.name for p in tmp_path.joinpath("out").iterdir()] == ["policy.onnx"]


class _Residual(torch.nn.Module):
    """Linear and ReLU layers whose forward is not their chain."""

    def __init__(self):
        super().__init__()
        self.a, self.act, self.b = torch.nn.Linear(N_IN, N_IN), torch.nn.ReLU(), torch.nn.Linear(N_IN, N_OUT)

    def forward(self, x):
        return self.b(self.act(self.a(x)) + x)


def test_export_refuses_modules_it_cannot_represent(tmp_path):
    torch.manual_seed(0)
    with pytest.raises(OnnxError, match="disagrees with the module"):
        export_onnx(_Residual(), tmp_path / "p.onnx", N_IN)
    module = torch.nn.Sequential(torch.nn.Linear(N_IN, 16), torch.nn.ELU(), torch.nn.Linear(16, N_OUT))
    with pytest.raises(OnnxError, match=r"unsupported module '1' \(ELU\)"):
        export_onnx(module, tmp_path / "p.onnx", N_IN)
    assert not (tmp_path / "p.onnx").exists()
    module = torch.nn.Sequential(torch.nn.Linear(N_IN, 16), torch.nn.Tanh(), torch.nn.Linear(16, N_OUT))
    with pytest.raises(OnnxError, match="takes 5 inputs"):
        export_onnx(module, tmp_path / "p.onnx", 7)


def test_export_tanh_sigmoid_roundtrip(tmp_path):
    torch.manual_seed(1)
    module = torch.nn.Sequential(torch.nn.Linear(N_IN, 16), torch.nn.Tanh(), torch.nn.Linear(16, 8),
                                 torch.nn.Sigmoid(), torch.nn.Linear(8, N_OUT))
    path = tmp_path / "policy.onnx"
    net = export_onnx(module, path, N_IN)
    assert net.activations == ("tanh", "sigmoid") == load_onnx(path).activations
    assert [n.op_type for n in onnx.load(str(path)).graph.node] == ["Gemm", "Tanh", "Gemm", "Sigmoid", "Gemm"]
    with torch.no_grad():
        expected = module(torch.tensor(_points(), dtype=torch.float32)).double().numpy()
    np.testing.assert_allclose(load_onnx(path).forward(_points()), expected, rtol=1e-5, atol=1e-5)


def test_tanh_and_sigmoid_nodes_close_layers(tmp_path):
    ref = random_network([N_IN, 8, 7, N_OUT], seed=11, activations=("tanh", "sigmoid"))
    nodes, inits, cur = [], [], "x"
    for i, (w, b) in enumerate(zip(ref.weights, ref.biases)):
        inits += [_const(f"W{i}", w.T), _const(f"b{i}", b)]
        nodes += [helper.make_node("MatMul", [cur, f"W{i}"], [f"m{i}"]),
                  helper.make_node("Add", [f"m{i}", f"b{i}"], ["y" if i == 2 else f"a{i}"])]
        if i < 2:
            nodes.append(helper.make_node(("Tanh", "Sigmoid")[i], [f"a{i}"], [f"h{i}"]))
            cur = f"h{i}"
    net = _agrees(_save(tmp_path, nodes, inits, ["batch", N_IN]), ref.forward)
    assert net.activations == ("tanh", "sigmoid")


def test_a_layer_skipping_an_activation_is_refused(tmp_path):
    w = _const("W", np.ones((N_IN, N_IN)))
    first = [helper.make_node("MatMul", ["x", "W"], ["m"]), helper.make_node("Relu", ["m"], ["h"])]
    for rest in ([helper.make_node("MatMul", ["x", "W"], ["y"])],
                 [helper.make_node("Relu", ["m"], ["h2"]), helper.make_node("MatMul", ["h2", "W"], ["y"])]):
        with pytest.raises(OnnxError, match="only a chain of layers"):
            load_onnx(_save(tmp_path, first + rest, [w], [1, N_IN]))


class _Head(torch.nn.Module):
    """A Tanh body with one of the output heads exporters write after the logits."""

    def __init__(self, head):
        super().__init__()
        self.body = torch.nn.Sequential(torch.nn.Linear(N_IN, 8), torch.nn.Tanh(), torch.nn.Linear(8, N_OUT))
        self.head = head

    def forward(self, x):
        return self.head(self.body(x))


HEADS = {
    "distribution probs (SB3)": lambda z: torch.distributions.Categorical(logits=z, validate_args=False).probs,
    "distribution log-probs": lambda z: torch.distributions.Categorical(logits=z, validate_args=False).logits,
    "log_softmax then softmax": lambda z: torch.softmax(torch.log_softmax(z, -1), -1),
    "softmax then clone": lambda z: torch.softmax(z, -1).clone(),
}


def _export_and_compare(tmp_path, head, **export):
    torch.manual_seed(3)
    module = _Head(head).eval()
    path = tmp_path / "head.onnx"
    torch.onnx.export(module, (torch.zeros(1, N_IN),), str(path), input_names=["obs"], **export)
    net = load_onnx(path)
    x = _points(200) * 3
    with torch.no_grad():
        logits = module.body(torch.tensor(x, dtype=torch.float32)).double().numpy()
    np.testing.assert_allclose(net.forward(x), logits, rtol=1e-5, atol=1e-5)
    full = run_onnxruntime(onnx.load(str(path)), x)
    assert np.array_equal(full.argmax(1), net.forward(x).argmax(1))
    assert check_against_onnxruntime(path, net, -3 * np.ones(N_IN), 3 * np.ones(N_IN), points=50) < 1e-4
    return [n.op_type for n in onnx.load(str(path)).graph.node], net


@pytest.mark.filterwarnings("ignore")
@pytest.mark.parametrize("head", HEADS)
def test_torch_exported_heads_are_dropped(tmp_path, head):
    ops, net = _export_and_compare(tmp_path, HEADS[head], dynamo=False, dynamic_axes={"obs": {0: "batch"}})
    assert net.activations == ("tanh",) and ops[:3] == ["Gemm", "Tanh", "Gemm"] and len(ops) > 3
    if head == "distribution probs (SB3)":
        assert ops[3:] == ["Constant", "ReduceLogSumExp", "Sub", "Softmax"]


@pytest.mark.slow
@pytest.mark.filterwarnings("ignore")
def test_torch_dynamo_export_softmax_identity(tmp_path):
    pytest.importorskip("onnxscript")
    ops, _ = _export_and_compare(tmp_path, HEADS["softmax then clone"], dynamo=True, optimize=False,
                                 dynamic_shapes=({0: torch.export.Dim("batch")},))
    assert ops[-2:] == ["Softmax", "Identity"]


def _tail_graph(tmp_path, tail, extra_inits=(), opset=13):
    ref, ws, bs = _mlp(seed=12)
    nodes = [helper.make_node("Gemm", ["x", "W0", "b0"], ["z0"], transB=1), helper.make_node("Relu", ["z0"], ["h0"]),
             helper.make_node("Gemm", ["h0", "W1", "b1"], ["z1"], transB=1), helper.make_node("Relu", ["z1"], ["h1"]),
             helper.make_node("Gemm", ["h1", "W2", "b2"], ["logits"], transB=1), *tail]
    inits = [_const(f"W{i}", w) for i, w in enumerate(ws)] + [_const(f"b{i}", b) for i, b in enumerate(bs)]
    return ref, _save(tmp_path, nodes, inits + list(extra_inits), ["batch", N_IN], opset=opset)


def test_handwritten_tails_in_any_order_are_dropped(tmp_path):
    tail = [helper.make_node("Softmax", ["logits"], ["p"], axis=-1), helper.make_node("Identity", ["p"], ["p1"]),
            helper.make_node("ReduceMax", ["p1"], ["mx"], axes=[1], keepdims=1),
            helper.make_node("Sub", ["p1", "mx"], ["s"]), helper.make_node("Mul", ["s", "two"], ["s2"]),
            helper.make_node("Add", ["half", "s2"], ["s3"]), helper.make_node("Flatten", ["s3"], ["f"]),
            helper.make_node("LogSoftmax", ["f"], ["ls"], axis=1), helper.make_node("Identity", ["ls"], ["i"]),
            helper.make_node("Cast", ["i"], ["y"], to=TensorProto.FLOAT)]
    ref, path = _tail_graph(tmp_path, tail, [_const("two", 2.0), _const("half", [[0.5]])])
    net = load_onnx(path)
    x = _points()
    np.testing.assert_allclose(net.forward(x), ref.forward(x), rtol=1e-5, atol=1e-5)
    assert np.array_equal(run_onnxruntime(onnx.load(str(path)), x).argmax(1), ref.forward(x).argmax(1))
    assert check_against_onnxruntime(path, net, -np.ones(N_IN), np.ones(N_IN), points=20) < 1e-4


def test_reduce_log_sum_exp_with_axes_input_opset18(tmp_path):
    tail = [helper.make_node("ReduceLogSumExp", ["logits", "axes"], ["lse"], keepdims=0),
            helper.make_node("Unsqueeze", ["lse", "axes"], ["lse1"]),
            helper.make_node("Sub", ["logits", "lse1"], ["y"])]
    ref, path = _tail_graph(tmp_path, tail, [_const("axes", [1], np.int64)], opset=18)
    np.testing.assert_allclose(load_onnx(path).forward(_points()), ref.forward(_points()), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("tail, inits, message", [
    ([helper.make_node("ReduceLogSumExp", ["logits"], ["lse"], axes=[1]),
      helper.make_node("Sub", ["lse", "logits"], ["y"])], [], "unsupported op Sub on the output of node 'lse'"),
    ([helper.make_node("Softmax", ["logits"], ["p"]), helper.make_node("Mul", ["p", "neg"], ["y"])],
     [_const("neg", -1.0)], "unsupported op Mul"),
    ([helper.make_node("Softmax", ["logits"], ["p"]), helper.make_node("Add", ["p", "vec"], ["y"])],
     [_const("vec", np.arange(N_OUT))], "unsupported op Add"),
    ([helper.make_node("ReduceMax", ["logits"], ["m"], axes=[0]), helper.make_node("Sub", ["logits", "m"], ["y"])],
     [], "one value"),
    ([helper.make_node("Softmax", ["logits"], ["p"], name="sm"), helper.make_node("Gemm", ["p", "Wx"], ["y"])],
     [_const("Wx", np.ones((N_OUT, 2)))], "only a decision-preserving tail may follow"),
    ([helper.make_node("ReduceLogSumExp", ["logits"], ["y"], axes=[1])], [], "one value per row"),
])
def test_tails_that_can_change_the_decision_are_refused(tmp_path, tail, inits, message):
    _, path = _tail_graph(tmp_path, tail, inits)
    with pytest.raises(OnnxError, match=message):
        load_onnx(path)


def _pinned_batch_graph(tmp_path):
    """A fixed batch of 1 pinned by a Reshape to [1, N_IN]: onnxruntime cannot batch it."""
    ref, ws, bs = _mlp(seed=13)
    nodes = [helper.make_node("Reshape", ["x", "shape"], ["r"]),
             helper.make_node("Gemm", ["r", "W0", "b0"], ["z0"], transB=1), helper.make_node("Relu", ["z0"], ["h0"]),
             helper.make_node("Gemm", ["h0", "W1", "b1"], ["z1"], transB=1), helper.make_node("Relu", ["z1"], ["h1"]),
             helper.make_node("Gemm", ["h1", "W2", "b2"], ["y"], transB=1)]
    inits = [_const("shape", [1, N_IN], np.int64)]
    inits += [_const(f"W{i}", w) for i, w in enumerate(ws)] + [_const(f"b{i}", b) for i, b in enumerate(bs)]
    return ref, _save(tmp_path, nodes, inits, [1, 1, N_IN])


def test_fixed_batch_graphs_run_batched_when_they_allow_it(tmp_path):
    ref, path = _tail_graph(tmp_path, [helper.make_node("Softmax", ["logits"], ["y"])])
    model = onnx.load(str(path))
    model.graph.input[0].type.tensor_type.shape.dim[0].dim_value = 1
    run, batched = onnx_io._runner(model)
    assert batched
    x = _points()
    probs = run(x)
    assert probs.shape == (len(x), N_OUT) and np.array_equal(probs.argmax(1), ref.forward(x).argmax(1))
    ref, path = _pinned_batch_graph(tmp_path)
    run, batched = onnx_io._runner(onnx.load(str(path)))
    assert not batched
    np.testing.assert_allclose(run(x), ref.forward(x), rtol=1e-5, atol=1e-5)


def test_unbatchable_graphs_are_checked_on_a_bounded_sample(tmp_path, monkeypatch):
    ref, path = _pinned_batch_graph(tmp_path)
    calls = []
    real = onnx_io._session

    def counting(model):
        session = real(model)
        run = session.run
        session_proxy = type("S", (), {"run": lambda self, *a: calls.append(1) or run(*a)})()
        return session_proxy

    monkeypatch.setattr(onnx_io, "_session", counting)
    monkeypatch.setattr(onnx_io, "MAX_UNBATCHED", 30)
    lower, upper = -np.ones((20, N_IN)), np.ones((20, N_IN))
    assert check_against_onnxruntime(path, load_onnx(path), lower, upper, points=10) < 1e-4
    assert len(calls) <= 30 + onnx_io._PROBES + 1
    other = Network(ref.weights, (*ref.biases[:-1], ref.biases[-1] + 0.01))
    with pytest.raises(OnnxError, match="disagrees with onnxruntime"):
        check_against_onnxruntime(path, other, lower, upper, points=10)


def _sb3_policy(action_space, **kwargs):
    pytest.importorskip("stable_baselines3")
    import gymnasium as gym
    from stable_baselines3.common.policies import ActorCriticPolicy

    torch.manual_seed(0)
    space = gym.spaces.Box(-1.0, 1.0, shape=(23,), dtype=np.float32)
    return ActorCriticPolicy(space, action_space, lambda _: 3e-4, **kwargs)


@pytest.mark.slow
@pytest.mark.parametrize("kwargs", [{}, {"share_features_extractor": False, "net_arch": [16]}])
def test_export_sb3_actor_critic_policy_writes_the_logits(tmp_path, kwargs):
    import gymnasium as gym

    policy = _sb3_policy(gym.spaces.Discrete(6), **kwargs)
    path = tmp_path / "sb3.onnx"
    net = export_onnx(policy, path, 23)
    assert net.activations == ("tanh",) * (len(net.weights) - 1) and net.output_size == 6
    obs = np.random.default_rng(0).uniform(-1, 1, size=(100, 23)).astype(np.float32)
    with torch.no_grad():
        dist = policy.get_distribution(torch.from_numpy(obs)).distribution
    loaded = load_onnx(path)
    assert np.array_equal(loaded.forward(obs).argmax(1), dist.logits.numpy().argmax(1))
    shift = loaded.forward(obs) - dist.logits.double().numpy()  # SB3 normalises the logits by a per-row constant
    np.testing.assert_allclose(shift - shift[:, :1], 0.0, atol=1e-5)


@pytest.mark.slow
def test_export_sb3_policy_with_continuous_actions_is_refused(tmp_path):
    import gymnasium as gym

    policy = _sb3_policy(gym.spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32))
    with pytest.raises(OnnxError, match="DiagGaussianDistribution; only a discrete action space"):
        export_onnx(policy, tmp_path / "sb3.onnx", 23)


@pytest.mark.slow
@pytest.mark.filterwarnings("ignore")
def test_sb3_probabilities_wrapper_exported_by_torch_loads(tmp_path):
    import gymnasium as gym

    policy = _sb3_policy(gym.spaces.Discrete(6))

    class Probabilities(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.policy = policy

        def forward(self, obs):
            return self.policy.get_distribution(obs).distribution.probs

    path = tmp_path / "probs.onnx"
    torch.onnx.export(Probabilities().eval(), (torch.zeros(1, 23),), str(path), input_names=["obs"], dynamo=False,
                      dynamic_axes={"obs": {0: "batch"}})
    assert [n.op_type for n in onnx.load(str(path)).graph.node][-3:] == ["ReduceLogSumExp", "Sub", "Softmax"]
    net = load_onnx(path)
    assert net.activations == ("tanh", "tanh")
    assert check_against_onnxruntime(path, net, -np.ones(23), np.ones(23), points=50) < 1e-4
    obs = np.random.default_rng(1).uniform(-1, 1, size=(100, 23)).astype(np.float32)
    assert np.array_equal(run_onnxruntime(onnx.load(str(path)), obs).argmax(1), net.forward(obs).argmax(1))


def test_an_action_export_is_read_as_the_scores_before_its_argmax(tmp_path):
    """stable-baselines3's export recipe in miniature: an actor and a critic side by side, the outputs the ArgMax of
    the actor's softmax (cast and reshaped), the value and a log-probability; the actor's scores are verified."""
    actor, critic = random_network([N_IN, 8, N_OUT], seed=1), random_network([N_IN, 6, 1], seed=2)
    inits, nodes = [], []
    for tag, net in (("a", actor), ("c", critic)):
        inits += [_const(f"{tag}W{i}", w.T) for i, w in enumerate(net.weights)]
        inits += [_const(f"{tag}b{i}", b) for i, b in enumerate(net.biases)]
        nodes += [helper.make_node("Gemm", ["x", f"{tag}W0", f"{tag}b0"], [f"{tag}z"]),
                  helper.make_node("Relu", [f"{tag}z"], [f"{tag}h"]),
                  helper.make_node("Gemm", [f"{tag}h", f"{tag}W1", f"{tag}b1"], [f"{tag}y"])]
    inits.append(_const("flat", [-1], np.int64))
    nodes += [helper.make_node("Softmax", ["ay"], ["p"], axis=1), helper.make_node("Log", ["p"], ["logp"]),
              helper.make_node("ArgMax", ["p"], ["i"], axis=1, keepdims=0),
              helper.make_node("Cast", ["i"], ["i64"], to=TensorProto.INT64),
              helper.make_node("Reshape", ["i64", "flat"], ["action"])]
    outputs = [helper.make_tensor_value_info("action", TensorProto.INT64, None),
               helper.make_tensor_value_info("cy", TensorProto.FLOAT, None),
               helper.make_tensor_value_info("logp", TensorProto.FLOAT, None)]
    graph = helper.make_graph(nodes, "sb3", [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, N_IN])],
                              outputs, inits)
    path = tmp_path / "sb3_recipe.onnx"
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)]), str(path))
    net = load_onnx(path)
    x = _points()
    np.testing.assert_allclose(net.forward(x), actor.forward(x), rtol=1e-5, atol=1e-5)
    assert check_against_onnxruntime(path, net, -np.ones(N_IN), np.ones(N_IN), points=20) < 1e-4


@pytest.mark.slow
@pytest.mark.filterwarnings("ignore")
def test_sb3_export_recipe_is_verified_as_its_actor(tmp_path):
    """The recipe of stable-baselines3's docs (``policy(obs, deterministic=True)``: actions, values, log-probs),
    exported by torch's TorchScript exporter (its default exporter fails on SB3's Categorical in torch 2.13)."""
    import gymnasium as gym

    policy = _sb3_policy(gym.spaces.Discrete(6))

    class OnnxableSB3Policy(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.policy = policy

        def forward(self, observation):
            return self.policy(observation, deterministic=True)

    path = tmp_path / "sb3.onnx"
    torch.onnx.export(OnnxableSB3Policy(), torch.randn(1, 23), str(path), opset_version=17, input_names=["input"],
                      dynamo=False)
    assert len(onnx.load(str(path)).graph.output) == 3
    net = load_onnx(path)
    assert net.activations == ("tanh", "tanh") and net.output_size == 6
    assert check_against_onnxruntime(path, net, -np.ones(23), np.ones(23), points=50) < 1e-4
    obs = np.random.default_rng(0).uniform(-1, 1, size=(100, 23)).astype(np.float32)
    actions = np.array([run_onnxruntime(onnx.load(str(path)), o[None])[0, 0] for o in obs[:10]])
    assert np.array_equal(actions, net.forward(obs[:10]).argmax(1))
