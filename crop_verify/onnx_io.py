"""ONNX policies: extract a ``Network`` from a feed-forward graph, cross-check it, and export one.

``load_onnx`` interprets the graph symbolically: every tensor is either a constant or an affine function
``A h + c`` of the current base (the network input, or the output of the last activation). Affine nodes (Gemm,
MatMul, Add/Sub/Mul/Div by constants, shape-only nodes) compose into the pending layer, Relu, Tanh and Sigmoid
close it, shape arithmetic on constants (Shape, Gather, Concat, Cast) is evaluated, inference-mode Dropout and
BatchNormalization are an identity and an affine map.

After the last affine layer any chain of nodes that keeps the order of each row's entries is dropped, since it
leaves argmax and argmin unchanged: Softmax, LogSoftmax, Identity, shape-only nodes, casts between float types,
adding or subtracting a per-row scalar (``logits - ReduceLogSumExp(logits)``, what torch exports for a
categorical distribution's log-probabilities) or a scalar constant, and scaling by a positive scalar constant.
(In float arithmetic such a tail can round two close scores to a tie; the extracted network gives the scores
before it.) External tensor data is read only from regular files inside the model's folder.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import torch
from onnx import TensorProto, helper, numpy_helper

from crop_verify.errors import InputError
from crop_verify.io import atomic_write_bytes
from crop_verify.network import Network

MIN_OPSET = 8
MAX_INPUTS = 4096  # values per input point: input splitting is for low-dimensional observations
MAX_ELEMENTS = 100_000_000  # elements of one tensor (800 MB as float64): larger ones are refused before loading


class OnnxError(InputError):
    """The ONNX file cannot be read as a feed-forward network, or disagrees with onnxruntime."""


@dataclass
class _Affine:
    """``A @ base + c`` reshaped to ``shape`` (batch dimension counted as 1)."""

    A: np.ndarray
    c: np.ndarray
    shape: tuple[int, ...]
    base: int


@dataclass
class _Monotone:
    """An order-preserving transform of each row of the logits ``value`` (tensor ``source``): only in the tail."""

    value: _Affine
    source: str
    node: str


@dataclass
class _RowScalar:
    """An input-dependent tensor with one value per row (e.g. ReduceLogSumExp): only to shift the tail's rows."""

    shape: tuple[int, ...]
    node: str


_ACTIVATIONS = {"Relu": "relu", "Tanh": "tanh", "Sigmoid": "sigmoid"}
_ON_CONSTANTS = {"Relu": lambda v: np.maximum(v, 0.0), "Tanh": np.tanh,
                 "Sigmoid": lambda v: 0.5 * (1.0 + np.tanh(0.5 * v))}
_REDUCE_OPS = {"ReduceLogSumExp", "ReduceMax", "ReduceMin", "ReduceMean", "ReduceSum"}


_SHAPE_OPS = {"Identity", "Flatten", "Reshape", "Squeeze", "Unsqueeze"}
_ARITH_OPS = {"Add", "Sub", "Mul", "Div"}
_CONSTANT_OPS = {"Gather", "Concat", "Cast"}  # shape arithmetic of exporters (x.view(x.size(0), -1))
_FLOATS = {TensorProto.FLOAT, TensorProto.DOUBLE, TensorProto.FLOAT16}


def _read_model(path: str | Path) -> onnx.ModelProto:
    """Load the model with its external data resolved strictly inside the model's folder."""
    path = Path(path)
    if not path.is_file():
        raise OnnxError(f"{path}: no such file")
    try:
        model = onnx.load(str(path), load_external_data=False)
    except Exception as exc:
        raise OnnxError(f"{path}: not a readable ONNX model ({type(exc).__name__})") from None
    folder = path.resolve().parent
    tensors = list(model.graph.initializer)
    for node in model.graph.node:
        tensors += [a.t for a in node.attribute if a.type == onnx.AttributeProto.TENSOR]
    for tensor in tensors:
        if tensor.data_location == TensorProto.EXTERNAL:
            _load_external(tensor, folder, path)
    return model


def _load_external(tensor: TensorProto, folder: Path, path: Path) -> None:
    info = {entry.key: entry.value for entry in tensor.external_data}
    location = info.get("location", "")
    where = f"{path}: tensor {tensor.name!r} has external data {location!r}"
    parts = Path(location).parts
    if not location or os.path.isabs(location) or ".." in parts or "\\" in location:
        raise OnnxError(f"{where}: only plain relative paths inside the model's folder are allowed")
    target = (folder / location).resolve()
    if not target.is_relative_to(folder) or not target.is_file():
        raise OnnxError(f"{where}: not a regular file inside the model's folder")
    try:
        offset = int(info.get("offset", 0) or 0)
        length = int(info["length"]) if info.get("length") else None
    except ValueError:
        raise OnnxError(f"{where}: offset and length must be integers") from None
    size, declared = target.stat().st_size, _tensor_bytes(tensor)
    if offset < 0 or (length is not None and length < 0):
        raise OnnxError(f"{where}: negative offset or length")
    length = size - offset if length is None else length
    if offset > size or offset + length > size:  # checked before reading: a huge declared length must not be allocated
        raise OnnxError(f"{where}: the file is shorter than the data it should hold ({offset + length} > {size} bytes)")
    if declared is not None and length != declared:
        raise OnnxError(f"{where}: {length} bytes for a tensor of {declared} bytes")
    with open(target, "rb") as f:
        f.seek(offset)
        data = f.read(length)
    tensor.raw_data = data
    del tensor.external_data[:]
    tensor.data_location = TensorProto.DEFAULT


def _tensor_bytes(tensor: TensorProto) -> int | None:
    """The bytes a tensor's raw data must hold (None for a type without a fixed size); too many raise."""
    count = math.prod(tensor.dims)
    if count > MAX_ELEMENTS:
        raise OnnxError(f"tensor {tensor.name!r} declares {count} elements; at most {MAX_ELEMENTS} are supported")
    dtype = _NUMPY_DTYPES.get(tensor.data_type) or {TensorProto.INT64: np.int64}.get(tensor.data_type)
    return None if dtype is None else count * np.dtype(dtype).itemsize


def _opset(model: onnx.ModelProto) -> int:
    versions = [o.version for o in model.opset_import if o.domain in ("", "ai.onnx")]
    return max(versions) if versions else MIN_OPSET


def _graph_input(model: onnx.ModelProto) -> tuple[onnx.ValueInfoProto, tuple[int | None, ...]]:
    """The one real input (initializers repeated in ``graph.input`` are skipped) and its dims.

    A leading ``None`` is a symbolic batch dimension; otherwise the input holds exactly one point.
    """
    graph = model.graph
    constants = {t.name for t in graph.initializer}
    inputs = [i for i in graph.input if i.name not in constants]
    if len(inputs) != 1:
        raise OnnxError(f"expected one graph input, found {len(inputs)}: {[i.name for i in inputs]}")
    dims = tuple(d.dim_value if d.HasField("dim_value") and d.dim_value > 0 else None
                 for d in inputs[0].type.tensor_type.shape.dim)
    name = inputs[0].name
    if not dims or any(d is None for d in dims[1:]) or (len(dims) == 1 and dims[0] is None):
        raise OnnxError(f"input {name!r} needs a known size in every dimension but the batch, got {list(dims)}")
    if len(dims) > 1 and dims[0] not in (None, 1):
        raise OnnxError(f"input {name!r} has a fixed batch of {dims[0]}; only 1 or a symbolic batch is supported")
    size = math.prod(dims[1:] if len(dims) > 1 else dims)
    if size > MAX_INPUTS:  # checked before the identity map of the input (size x size floats) is allocated
        raise OnnxError(f"input {name!r} has {size} values per point; at most {MAX_INPUTS} are supported")
    return inputs[0], dims


def _attrs(node: onnx.NodeProto) -> dict:
    return {a.name: helper.get_attribute_value(a) for a in node.attribute}


def _constant_node(node: onnx.NodeProto) -> np.ndarray:
    attrs = _attrs(node)
    if "value" in attrs:
        return numpy_helper.to_array(attrs["value"])
    for key, dtype in (("value_float", np.float32), ("value_floats", np.float32),
                       ("value_int", np.int64), ("value_ints", np.int64)):
        if key in attrs:
            return np.array(attrs[key], dtype=dtype)
    raise OnnxError(f"Constant node {node.name!r}: unsupported value attribute {sorted(attrs)}")


def _new_shape(op: str, shape: tuple[int, ...], attrs: dict, extra: np.ndarray | None) -> tuple[int, ...]:
    """Shape after a shape-only node (the batch dimension is 1)."""
    rank = len(shape)
    if op == "Identity":
        return shape
    if op == "Flatten":
        axis = attrs.get("axis", 1) % (rank + 1) if rank else 0
        return (math.prod(shape[:axis]), math.prod(shape[axis:]))
    if op == "Reshape":
        target = [int(v) for v in np.asarray(extra).reshape(-1)]
        out = [shape[i] if v == 0 and not attrs.get("allowzero", 0) else v for i, v in enumerate(target)]
        if out.count(-1) == 1:
            known = math.prod(v for v in out if v != -1)
            out[out.index(-1)] = math.prod(shape) // known if known else 0
        return tuple(out)
    axes = attrs.get("axes") if extra is None else [int(v) for v in np.asarray(extra).reshape(-1)]
    if op == "Squeeze":
        if axes is None:
            return tuple(d for d in shape if d != 1)
        axes = {a % rank for a in axes}
        return tuple(d for i, d in enumerate(shape) if i not in axes)
    out_rank = rank + len(axes)
    axes = sorted(a % out_rank for a in axes)
    out = list(shape)
    for a in axes:
        out.insert(a, 1)
    return tuple(out)


def load_onnx(path: str | Path) -> Network:
    """Extract the feed-forward network of an ONNX file; anything else raises ``OnnxError`` naming the node."""
    path = Path(path)
    model = _read_model(path)
    try:
        return _extract(model)[0]
    except OnnxError as exc:
        raise OnnxError(f"{path}: {exc}") from None


def _initializer(tensor: TensorProto) -> np.ndarray:
    """An initializer as an array (float64 unless int64), its size checked before it is allocated."""
    _tensor_bytes(tensor)
    try:
        array = numpy_helper.to_array(tensor)
    except (ValueError, TypeError) as exc:
        raise OnnxError(f"initializer {tensor.name!r} is malformed ({_first_line(exc)})") from None
    return array if tensor.data_type == TensorProto.INT64 else array.astype(np.float64)


def _first_line(exc: Exception) -> str:
    return (str(exc).splitlines() or [type(exc).__name__])[0][:200]


def _scores_before_argmax(model: onnx.ModelProto) -> onnx.ModelProto:
    """The model cut to the scores its first output is the ArgMax of (through casts and reshapes), its other
    outputs dropped; any other model unchanged.

    An action export (stable-baselines3's recipe wraps ``policy(obs, deterministic=True)`` and exports the action,
    the value and the log-probability) decides the argmax of those scores, which is what a property is stated
    about; the critic's layers, which are no part of that chain, go with the other outputs.
    """
    graph = model.graph
    producer = {out: node for node in graph.node for out in node.output}
    node = producer.get(graph.output[0].name) if graph.output else None
    while node is not None and node.op_type in ("Cast", "Identity", "Reshape", "Squeeze", "Unsqueeze", "Flatten"):
        node = producer.get(node.input[0])
    if node is None or node.op_type != "ArgMax" or _attrs(node).get("axis", 0) not in (1, -1):
        return model
    scores = node.input[0]
    elem = next((v.type.tensor_type.elem_type for v in graph.value_info if v.name == scores),
                graph.input[0].type.tensor_type.elem_type)
    cut = _with_output(model, scores)  # a copy: the first output is the ArgMax's, not the scores
    cut.graph.output[0].type.tensor_type.elem_type = elem
    return cut


def _extract(model: onnx.ModelProto) -> tuple[Network, str]:
    """The network and the name of the tensor holding its outputs (before any decision-preserving tail)."""
    model = _scores_before_argmax(model)
    opset = _opset(model)
    if opset < MIN_OPSET:
        raise OnnxError(f"opset {opset} is older than {MIN_OPSET}, not supported")
    graph = model.graph
    inp, dims = _graph_input(model)
    values: dict[str, np.ndarray | _Affine | _Monotone | _RowScalar] = {
        t.name: _initializer(t) for t in graph.initializer}
    shape = (1, *dims[1:]) if len(dims) > 1 else dims
    n = math.prod(shape)
    values[inp.name] = _Affine(np.eye(n), np.zeros(n), shape, 0)
    layers: list[tuple[np.ndarray, np.ndarray]] = []
    activations: list[str] = []

    for node in graph.node:
        label = f"node {node.name or node.output[0]!r} ({node.op_type})"
        if node.domain not in ("", "ai.onnx"):
            raise OnnxError(f"unsupported op {node.domain}.{node.op_type} in {label}")
        args = []
        for name in node.input:
            if name and name not in values:
                raise OnnxError(f"{label} reads {name!r}, which no earlier node produces")
            args.append(values[name] if name else None)
        first = args[0] if args else None
        if any(isinstance(a, _Monotone | _RowScalar) for a in args) or (
                isinstance(first, _Affine) and node.op_type in _TAIL_STARTS):
            out = _tail(node, args, opset, label)
        else:
            out = _apply(node, args, opset, label, layers, activations)
        values[node.output[0]] = out

    if len(graph.output) != 1:
        raise OnnxError(f"expected one graph output, found {len(graph.output)}: {[o.name for o in graph.output]}")
    name = graph.output[0].name
    result = values.get(name)
    if isinstance(result, _Monotone):
        result, name = result.value, result.source
    if isinstance(result, _RowScalar):
        raise OnnxError(f"the graph output is one value per row ({result.node}), not action scores")
    if not isinstance(result, _Affine):
        raise OnnxError(f"the graph output {graph.output[0].name!r} does not depend on the input")
    if result.shape[-1] != len(result.c) or math.prod(result.shape) != len(result.c):
        raise OnnxError(f"the graph output has shape {result.shape}, expected a vector of action scores")
    if result.base != len(layers):
        raise OnnxError("the graph output skips the last activation; only a chain of layers is supported")
    layers.append((result.A, result.c))
    try:
        return Network.from_layers(layers, activations), name
    except ValueError as exc:
        raise OnnxError(str(exc)) from None


def _apply(node: onnx.NodeProto, args: list, opset: int, label: str,
           layers: list[tuple[np.ndarray, np.ndarray]], activations: list[str]) -> np.ndarray | _Affine:
    op, attrs = node.op_type, _attrs(node)
    first = args[0] if args else None
    if op == "Constant":
        return _constant_node(node)
    if op == "Shape":
        start, end = attrs.get("start", 0), attrs.get("end", None)
        return np.array(first.shape[start:end], dtype=np.int64)
    if op == "Cast" and isinstance(first, _Affine) and attrs.get("to") in _FLOATS:
        return first
    if op in _CONSTANT_OPS:
        if not all(isinstance(a, np.ndarray) for a in args):
            raise OnnxError(f"unsupported op {op} on an input-dependent tensor in {label}")
        if op == "Gather":
            return np.asarray(np.take(args[0], args[1].astype(np.int64), axis=attrs.get("axis", 0)))
        if op == "Concat":
            return np.concatenate([np.atleast_1d(a) for a in args], axis=attrs.get("axis", 0))
        return first.astype(helper.tensor_dtype_to_np_dtype(attrs["to"]))
    if op in _SHAPE_OPS:
        if isinstance(first, np.ndarray):
            return first.reshape(_new_shape(op, first.shape, attrs, _shape_argument(args, label)))
        return _Affine(first.A, first.c, _reshaped(op, first.shape, attrs, args, label), first.base)
    if op in _ARITH_OPS:
        return _arith(op, args, label)
    if op in _ACTIVATIONS:
        if isinstance(first, np.ndarray):
            return _ON_CONSTANTS[op](first)
        if first.base != len(layers):
            raise OnnxError(f"{label}: its input skips an activation; only a chain of layers is supported")
        layers.append((first.A, first.c))
        activations.append(_ACTIVATIONS[op])
        m = len(first.c)
        return _Affine(np.eye(m), np.zeros(m), first.shape, len(layers))
    if op == "Dropout" and isinstance(first, _Affine) and len(node.output) == 1:
        return first
    if op == "BatchNormalization" and isinstance(first, _Affine) and len(node.output) == 1:
        return _batch_norm(args, attrs, label)
    if op == "Gemm":
        return _gemm(args, attrs, label)
    if op == "MatMul":
        return _matmul(args, label)
    raise OnnxError(f"unsupported op {op} in {label}")


def _shape_argument(args: list, label: str) -> np.ndarray | None:
    extra = args[1] if len(args) > 1 else None
    if extra is not None and not isinstance(extra, np.ndarray):
        raise OnnxError(f"{label}: the shape argument depends on the input")
    return extra


def _reshaped(op: str, shape: tuple[int, ...], attrs: dict, args: list, label: str) -> tuple[int, ...]:
    """The new shape of an input-dependent tensor after a shape-only node, checked to keep every element."""
    new = _new_shape(op, shape, attrs, _shape_argument(args, label))
    if math.prod(new) != math.prod(shape) or any(d < 1 for d in new):
        raise OnnxError(f"{label}: cannot reshape {shape} to {new}")
    return new


_TAIL_STARTS = {"Softmax", "LogSoftmax", *_REDUCE_OPS}


def _tail(node: onnx.NodeProto, args: list, opset: int, label: str) -> _Monotone | _RowScalar:
    """A node of the decision-preserving tail: it keeps the order of each row's scores, or gives a per-row scalar.

    Scores are the last affine layer's output (``_Affine``) or an order-preserving transform of it (``_Monotone``).
    """
    op, attrs = node.op_type, _attrs(node)
    first = args[0]

    def scores(value: object, index: int) -> _Monotone | None:
        if isinstance(value, _Affine):
            return _Monotone(value, node.input[index], label)
        return value if isinstance(value, _Monotone) else None

    def with_shape(m: _Monotone, shape: tuple[int, ...]) -> _Monotone:
        return _Monotone(_Affine(m.value.A, m.value.c, shape, m.value.base), m.source, label)

    if op == "Cast" and attrs.get("to") in _FLOATS and isinstance(first, _Monotone | _RowScalar):
        return first
    if op in _SHAPE_OPS and isinstance(first, _Monotone):
        return with_shape(first, _reshaped(op, first.value.shape, attrs, args, label))
    if op in _SHAPE_OPS and isinstance(first, _RowScalar):
        return _RowScalar(_reshaped(op, first.shape, attrs, args, label), label)
    if op in ("Softmax", "LogSoftmax") and scores(first, 0) is not None:
        m = scores(first, 0)
        shape = m.value.shape
        axis = attrs.get("axis", -1 if opset >= 13 else 1) % len(shape)
        span = shape[axis] if opset >= 13 else math.prod(shape[axis:])
        if span != len(m.value.c):
            raise OnnxError(f"{label}: must act on the whole output vector, not axis {axis} of {shape}")
        return with_shape(m, shape)
    if op in _REDUCE_OPS and scores(first, 0) is not None:
        return _RowScalar(_reduced_shape(scores(first, 0).value.shape, attrs, args, opset, op, label), label)
    if op in _ARITH_OPS and len(args) == 2:
        out = _tail_arith(op, args, [scores(a, i) for i, a in enumerate(args)], label)
        if out is not None:
            return out
    tail = next(a for a in args if isinstance(a, _Monotone | _RowScalar))
    raise OnnxError(f"unsupported op {op} on the output of {tail.node}, which only a decision-preserving tail "
                    f"may follow, in {label}")


def _tail_arith(op: str, args: list, scores: list, label: str) -> _Monotone | _RowScalar | None:
    """Shifts of scores by a per-row or constant scalar, positive scalings; ``None`` if the node is none of these."""
    a, b = args
    sa, sb = scores

    def scalar(v: object) -> bool:
        return isinstance(v, _RowScalar) or (isinstance(v, np.ndarray) and v.size == 1)

    def shifted(m: _Monotone, other: object) -> _Monotone | None:
        shape = _broadcast(label, m.value.shape, other.shape)
        if math.prod(shape) != len(m.value.c):
            return None
        return _Monotone(_Affine(m.value.A, m.value.c, shape, m.value.base), m.source, label)

    if op in ("Add", "Sub") and sa is not None and sb is None and scalar(b):
        return shifted(sa, b)
    if op == "Add" and sb is not None and sa is None and scalar(a):
        return shifted(sb, a)
    if op in ("Mul", "Div") and sa is not None and isinstance(b, np.ndarray) and b.size == 1 and b.item() > 0:
        return shifted(sa, b)
    if op == "Mul" and sb is not None and isinstance(a, np.ndarray) and a.size == 1 and a.item() > 0:
        return shifted(sb, a)
    if op in ("Add", "Sub") and sa is None and sb is None and all(scalar(v) for v in args):
        return _RowScalar(_broadcast(label, a.shape, b.shape), label)
    return None


def _reduced_shape(shape: tuple[int, ...], attrs: dict, args: list, opset: int, op: str,
                   label: str) -> tuple[int, ...]:
    """The shape after a Reduce node; it must leave one value per row (batch dimension 1)."""
    axes_from_input = opset >= 18 or (op == "ReduceSum" and opset >= 13)
    axes = attrs.get("axes")
    if axes_from_input:
        given = args[1] if len(args) > 1 else None
        if given is not None and not isinstance(given, np.ndarray):
            raise OnnxError(f"{label}: the axes depend on the input")
        axes = None if given is None or given.size == 0 else [int(v) for v in given.reshape(-1)]
    if axes is None and attrs.get("noop_with_empty_axes", 0):
        axes = []
    rank = len(shape)
    axes = set(range(rank)) if axes is None else {a % rank for a in axes}
    if attrs.get("keepdims", 1):
        out = tuple(1 if i in axes else d for i, d in enumerate(shape))
    else:
        out = tuple(d for i, d in enumerate(shape) if i not in axes)
    if math.prod(out) != 1:
        raise OnnxError(f"{label}: only a reduction of each row to one value is supported, not to shape {out}")
    return out


def _broadcast(label: str, *shapes: tuple[int, ...]) -> tuple[int, ...]:
    """The broadcast shape of ``shapes``, checked before any arithmetic: one line naming the node otherwise."""
    try:
        return tuple(np.broadcast_shapes(*shapes))
    except ValueError:
        raise OnnxError(f"{label}: shapes {' and '.join(map(str, shapes))} do not broadcast") from None


def _arith(op: str, args: list, label: str) -> np.ndarray | _Affine:
    a, b = args
    if isinstance(a, np.ndarray) and isinstance(b, np.ndarray):
        _broadcast(label, a.shape, b.shape)
        return {"Add": np.add, "Sub": np.subtract, "Mul": np.multiply, "Div": np.divide}[op](a, b)
    if isinstance(a, _Affine) and isinstance(b, _Affine):
        if op not in ("Add", "Sub") or a.base != b.base or a.shape != b.shape:
            raise OnnxError(f"unsupported op {op} of two input-dependent tensors in {label}")
        sign = 1.0 if op == "Add" else -1.0
        return _Affine(a.A + sign * b.A, a.c + sign * b.c, a.shape, a.base)
    value, const, value_first = (a, b, True) if isinstance(a, _Affine) else (b, a, False)
    shape = _broadcast(label, value.shape, const.shape)
    if math.prod(shape) != len(value.c):
        raise OnnxError(f"{label}: constant of shape {const.shape} broadcasts {value.shape} to {shape}")
    k = np.broadcast_to(const.astype(np.float64), shape).reshape(-1)
    if op == "Add":
        return _Affine(value.A, value.c + k, shape, value.base)
    if op == "Sub":
        if value_first:
            return _Affine(value.A, value.c - k, shape, value.base)
        return _Affine(-value.A, k - value.c, shape, value.base)
    if op == "Div":
        if not value_first:
            raise OnnxError(f"unsupported op Div of a constant by an input-dependent tensor in {label}")
        if np.any(k == 0):
            raise OnnxError(f"{label}: division by zero")
        k = 1.0 / k
    return _Affine(value.A * k[:, None], value.c * k, shape, value.base)


def _batch_norm(args: list, attrs: dict, label: str) -> _Affine:
    """Inference-mode batch normalisation over the features: ``scale * (x - mean) / sqrt(var + eps) + bias``."""
    value, *params = args
    m = len(value.c)
    per_feature = all(isinstance(p, np.ndarray) and p.size == m for p in params)
    if len(value.shape) < 2 or value.shape[1] != m or not per_feature:
        raise OnnxError(f"{label}: only constant per-feature normalisation of a vector of shape (1, m) is supported")
    scale, bias, mean, var = (p.reshape(-1) for p in params)
    k = scale / np.sqrt(var + float(attrs.get("epsilon", 1e-5)))
    return _Affine(value.A * k[:, None], (value.c - mean) * k + bias, value.shape, value.base)


def _gemm(args: list, attrs: dict, label: str) -> _Affine:
    a, b = args[0], args[1]
    c = args[2] if len(args) > 2 else None
    if not isinstance(a, _Affine) or not isinstance(b, np.ndarray) or isinstance(c, _Affine):
        raise OnnxError(f"{label}: only input @ constant weights (+ constant bias) is supported")
    m = len(a.c)
    if a.shape != ((m, 1) if attrs.get("transA", 0) else (1, m)):
        raise OnnxError(f"{label}: input of shape {a.shape} is not a single row vector")
    weight = b.T if attrs.get("transB", 0) else b
    if weight.ndim != 2 or weight.shape[0] != m:
        raise OnnxError(f"{label}: weights of shape {b.shape} do not fit an input of {m} values")
    alpha, beta = float(attrs.get("alpha", 1.0)), float(attrs.get("beta", 1.0))
    k = weight.shape[1]
    bias = np.zeros(k) if c is None else beta * np.broadcast_to(c, (1, k)).reshape(-1)
    return _Affine(alpha * weight.T @ a.A, alpha * weight.T @ a.c + bias, (1, k), a.base)


def _matmul(args: list, label: str) -> _Affine:
    a, b = args
    if not isinstance(a, _Affine) or not isinstance(b, np.ndarray):
        raise OnnxError(f"{label}: only input @ constant weights is supported")
    m = len(a.c)
    if a.shape[-1] != m or b.ndim not in (1, 2) or b.shape[0] != m:
        raise OnnxError(f"{label}: cannot multiply an input of shape {a.shape} by weights of shape {b.shape}")
    weight = b.reshape(m, -1)
    shape = a.shape[:-1] + ((weight.shape[1],) if b.ndim == 2 else ())
    return _Affine(weight.T @ a.A, weight.T @ a.c, shape or (1,), a.base)


def _session(model: onnx.ModelProto) -> ort.InferenceSession:
    options = ort.SessionOptions()
    options.log_severity_level = 3
    try:
        return ort.InferenceSession(model.SerializeToString(), options, providers=["CPUExecutionProvider"])
    except Exception as exc:
        raise OnnxError(f"onnxruntime cannot run the model ({str(exc).splitlines()[0][:200]})") from None


_NUMPY_DTYPES = {TensorProto.FLOAT: np.float32, TensorProto.DOUBLE: np.float64, TensorProto.FLOAT16: np.float16}


BATCH_ROWS = 65_536  # points per onnxruntime call: bounds its memory on large checks
MAX_UNBATCHED = 20_000  # points checked when the graph takes one point per call (about 0.5 s)
_PROBES = 8  # points that must agree one by one and batched before a fixed-batch graph is run batched


def _dynamic_batch(model: onnx.ModelProto) -> onnx.ModelProto:
    """A copy of a fixed-batch model whose input and outputs have a symbolic batch dimension."""
    model = onnx.ModelProto.FromString(model.SerializeToString())
    inp, _ = _graph_input(model)
    dim = inp.type.tensor_type.shape.dim[0]
    dim.Clear()
    dim.dim_param = "batch"
    for out in model.graph.output:
        out.type.tensor_type.ClearField("shape")
    del model.graph.value_info[:]
    return model


def _runner(model: onnx.ModelProto) -> tuple[Callable[[np.ndarray], np.ndarray], bool]:
    """A function from points (k, n) to onnxruntime's outputs (k, m), and whether it runs them in batches.

    A graph with a fixed batch of 1 is run with a symbolic batch dimension when that gives the outputs of one
    point at a time on a few probe points (the graph allows it: no shape constant pins the batch); otherwise it
    is run one point per call.
    """
    inp, dims = _graph_input(model)
    dtype = _NUMPY_DTYPES.get(inp.type.tensor_type.elem_type)
    if dtype is None:
        raise OnnxError(f"input {inp.name!r} has a non-float element type")

    def batched(session: ort.InferenceSession) -> Callable[[np.ndarray], np.ndarray]:
        def run(x: np.ndarray) -> np.ndarray:
            x = np.asarray(x).astype(dtype).reshape(len(x), *dims[1:])
            parts = [session.run(None, {inp.name: x[i:i + BATCH_ROWS]})[0].reshape(len(x[i:i + BATCH_ROWS]), -1)
                     for i in range(0, len(x), BATCH_ROWS)]
            return np.concatenate(parts).astype(np.float64) if parts else np.zeros((0, 0))
        return run

    if dims[0] is None:
        return batched(_session(model)), True
    single = _session(model)

    def one_by_one(x: np.ndarray) -> np.ndarray:
        x = np.asarray(x).astype(dtype)
        rows = [single.run(None, {inp.name: point.reshape(dims)})[0] for point in x]
        return np.asarray(rows, dtype=np.float64).reshape(len(x), -1)

    if len(dims) == 1:
        return one_by_one, False
    probe = np.random.default_rng(0).uniform(-1.0, 1.0, size=(_PROBES, math.prod(dims[1:])))
    expected = one_by_one(probe)
    try:
        run = batched(_session(_dynamic_batch(model)))
        got = run(probe)
    except Exception:  # onnxruntime refuses the batch: a Reshape or another node pins it
        return one_by_one, False
    scale = max(1.0, float(np.max(np.abs(expected))))
    if got.shape != expected.shape or not np.max(np.abs(got - expected)) <= 1e-5 * scale:
        return one_by_one, False
    return run, True


def onnx_runner(path: str | Path) -> Callable[[np.ndarray], np.ndarray]:
    """A function from points (k, n) to the outputs (k, m) of the whole model at ``path``, run by onnxruntime
    (as a competition checks a counterexample: every node, its own input type)."""
    return _runner(_read_model(path))[0]


def run_onnxruntime(model: onnx.ModelProto, x: np.ndarray) -> np.ndarray:
    """Outputs of onnxruntime for points ``x`` (k, n); a fixed-batch graph is re-batched when it allows it."""
    return _runner(model)[0](x)


def _with_output(model: onnx.ModelProto, name: str) -> onnx.ModelProto:
    """A copy of the model whose only output is the tensor ``name``, without the nodes it does not need."""
    graph = model.graph
    if graph.output and graph.output[0].name == name:
        return model
    elem = graph.output[0].type.tensor_type.elem_type if graph.output else TensorProto.FLOAT
    model = onnx.ModelProto.FromString(model.SerializeToString())
    graph = model.graph
    needed, keep = {name}, []
    for node in reversed(graph.node):
        if needed.intersection(node.output):
            keep.append(node)
            needed.update(i for i in node.input if i)
    del graph.node[:]
    graph.node.extend(reversed(keep))
    del graph.output[:]
    graph.output.append(helper.make_tensor_value_info(name, elem or TensorProto.FLOAT, None))
    return model


def check_against_onnxruntime(path: str | Path, net: Network, lower: np.ndarray, upper: np.ndarray,
                              points: int = 64, seed: int = 0, rtol: float = 1e-4) -> float:
    """Compare ``net`` with onnxruntime on the corners, centres and ``points`` random points of every box.

    onnxruntime is run up to the network's outputs, so a decision-preserving tail (Softmax, ...) is left out on
    both sides. A graph that only takes one point per call is checked on a fixed, seeded sample of
    ``MAX_UNBATCHED`` of those points. Returns the largest difference relative to the largest output magnitude
    (at least 1); raises ``OnnxError`` when it exceeds ``rtol`` (the network must not be verified then).
    """
    model = _scores_before_argmax(_read_model(path))
    try:
        model = _with_output(model, _extract(model)[1])
    except OnnxError as exc:
        raise OnnxError(f"{path}: {exc}") from None
    lower = np.atleast_2d(np.asarray(lower, dtype=np.float64))
    upper = np.atleast_2d(np.asarray(upper, dtype=np.float64))
    rng = np.random.default_rng(seed)
    u = rng.random((points, lower.shape[1]))
    x = np.concatenate([lower, upper, (lower + upper) / 2,
                        (lower[:, None, :] + (upper - lower)[:, None, :] * u).reshape(-1, lower.shape[1])])
    run, batched = _runner(model)
    if not batched and len(x) > MAX_UNBATCHED:
        x = x[np.sort(rng.choice(len(x), MAX_UNBATCHED, replace=False))]
    inp, _ = _graph_input(model)
    x = x.astype(_NUMPY_DTYPES.get(inp.type.tensor_type.elem_type, np.float64)).astype(np.float64)
    expected = net.forward(x)
    got = run(x)
    if got.shape != expected.shape:
        raise OnnxError(f"{path}: onnxruntime gives {got.shape[1]} outputs, the extracted network {net.output_size}")
    error = float(np.max(np.abs(got - expected)) / max(1.0, float(np.max(np.abs(expected)))))
    if not error <= rtol:
        raise OnnxError(f"{path}: the extracted network disagrees with onnxruntime "
                        f"(max relative error {error:.3g} > {rtol:g}); refusing to verify it")
    return error


def network_to_onnx(net: Network, input_name: str = "obs", output_name: str = "logits",
                    opset: int = 17, dtype: type = np.float32) -> onnx.ModelProto:
    """An ONNX graph (Gemm nodes, a Relu, Tanh or Sigmoid node between them; dynamic batch axis) computing ``net``."""
    elem = helper.np_dtype_to_tensor_dtype(np.dtype(dtype))
    op_types = {kind: op for op, kind in _ACTIVATIONS.items()}
    nodes, inits, current = [], [], input_name
    last = len(net.weights) - 1
    for i, (w, b) in enumerate(zip(net.weights, net.biases)):
        inits += [numpy_helper.from_array(w.astype(dtype), f"W{i}"), numpy_helper.from_array(b.astype(dtype), f"b{i}")]
        out = output_name if i == last else f"z{i}"
        nodes.append(helper.make_node("Gemm", [current, f"W{i}", f"b{i}"], [out], name=f"gemm{i}", transB=1))
        if i < last:
            kind = net.activations[i]
            nodes.append(helper.make_node(op_types[kind], [out], [f"h{i}"], name=f"{kind}{i}"))
            current = f"h{i}"
    graph = helper.make_graph(
        nodes, "policy", [helper.make_tensor_value_info(input_name, elem, ["batch", net.input_size])],
        [helper.make_tensor_value_info(output_name, elem, ["batch", net.output_size])], inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", opset)], producer_name="crop-verify")
    model.ir_version = min(model.ir_version, 8)
    onnx.checker.check_model(model)
    return model


def logits_path(module: torch.nn.Module) -> tuple[torch.nn.Module, Callable[[torch.Tensor], torch.Tensor]]:
    """The layers from observation to action scores, and the module's own computation of those scores.

    A plain module is its own path. A stable-baselines3 ``ActorCriticPolicy`` (recognised by its attributes, so
    the package need not be imported) holds an actor and a critic; its path is the actor's features extractor,
    ``mlp_extractor.policy_net`` and ``action_net``, and the reference is the policy's own actor computation.
    """
    if not all(hasattr(module, a) for a in ("mlp_extractor", "action_net", "pi_features_extractor", "action_dist")):
        return module, module
    dist = type(module.action_dist).__name__
    if dist != "CategoricalDistribution":
        raise OnnxError(f"the stable-baselines3 policy has a {dist}; only a discrete action space "
                        "(CategoricalDistribution, whose logits decide the action) can be exported")
    shape = getattr(getattr(module, "observation_space", None), "shape", None)
    if shape is None or len(shape) != 1:
        raise OnnxError(f"the stable-baselines3 policy observes shape {shape}; only vector observations are supported")

    def logits(obs: torch.Tensor) -> torch.Tensor:
        features = module.extract_features(obs)  # a pair (actor's, critic's) when the extractor is not shared
        if isinstance(features, tuple):
            features = features[0]
        return module.action_net(module.mlp_extractor.forward_actor(features))

    actor = torch.nn.Sequential(module.pi_features_extractor, module.mlp_extractor.policy_net, module.action_net)
    return actor, logits


def export_onnx(module: torch.nn.Module, path: str | Path, input_size: int, input_name: str = "obs",
                output_name: str = "logits", points: int = 256, seed: int = 0, rtol: float = 1e-4) -> Network:
    """Write ``module`` as an obs -> logits ONNX graph, atomically, and check it; return the network written.

    ``module`` is a chain of Linear layers with ReLU, Tanh or Sigmoid between them, or a stable-baselines3
    ``ActorCriticPolicy`` with discrete actions (its actor's logits are written; the critic is left out). The
    written file is run with onnxruntime on ``points`` random observations in [-1, 1] and compared with the
    module's own output; a disagreement (e.g. a ``forward`` that is not the chain of its layers) raises
    ``OnnxError`` and writes nothing.
    """
    actor, reference = logits_path(module)
    try:
        net = Network.from_torch(actor)
    except ValueError as exc:
        raise OnnxError(f"exporting to {path}: {exc}") from None
    if net.input_size != input_size:
        raise OnnxError(f"the module takes {net.input_size} inputs, not {input_size}")
    model = network_to_onnx(net, input_name, output_name)
    x = np.random.default_rng(seed).uniform(-1.0, 1.0, size=(points, input_size)).astype(np.float32)
    param = next(iter(actor.parameters()))
    with torch.no_grad():
        expected = reference(torch.from_numpy(x).to(dtype=param.dtype, device=param.device)).double().cpu().numpy()
    got = run_onnxruntime(model, x)
    error = (float(np.max(np.abs(got - expected)) / max(1.0, float(np.max(np.abs(expected)))))
             if got.shape == expected.shape else math.inf)
    if not error <= rtol:
        raise OnnxError(f"exporting to {path}: the ONNX graph disagrees with the module (max relative error "
                        f"{error:.3g}); only a chain of Linear layers with ReLU, Tanh or Sigmoid between them "
                        "can be exported")
    atomic_write_bytes(path, model.SerializeToString())
    return net
