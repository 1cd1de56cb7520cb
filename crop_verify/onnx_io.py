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

import contextvars
import math
import os
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import torch
from onnx import TensorProto, helper, numpy_helper

from crop_verify import execution
from crop_verify.errors import InputError
from crop_verify.io import atomic_write_bytes, read_bytes
from crop_verify.limits import MAX_DATA_BYTES
from crop_verify.network import Network

MIN_OPSET = 8
MAX_INPUTS = 4096  # values per input point: input splitting is for low-dimensional observations
MAX_ELEMENTS = 100_000_000  # elements of one tensor (800 MB as float64): larger ones are refused before computing


class OnnxError(InputError):
    """The ONNX file cannot be read as a feed-forward network, or disagrees with onnxruntime."""


@dataclass
class _Affine:
    """``A @ base + c`` reshaped to ``shape`` (batch dimension counted as 1); as the graph computes it in floating
    point, within ``E @ |base| + e`` of that (``execution.py``'s rules; None: exact, as the input itself)."""

    A: np.ndarray
    c: np.ndarray
    shape: tuple[int, ...]
    base: int
    E: np.ndarray | None = None
    e: np.ndarray | None = None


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
_TAIL_STARTS = {"Softmax", "LogSoftmax", *_REDUCE_OPS}


_SHAPE_OPS = {"Identity", "Flatten", "Reshape", "Squeeze", "Unsqueeze"}
_ARITH_OPS = {"Add", "Sub", "Mul", "Div"}
_CONSTANT_OPS = {"Gather", "Concat", "Cast"}  # shape arithmetic of exporters (x.view(x.size(0), -1))
_FLOATS = {TensorProto.FLOAT, TensorProto.DOUBLE, TensorProto.FLOAT16}
_PRECISIONS = {TensorProto.FLOAT: execution.FLOAT32, TensorProto.DOUBLE: execution.FLOAT64,
               TensorProto.FLOAT16: execution.FLOAT16}
_PRECISION: contextvars.ContextVar[execution.Precision] = contextvars.ContextVar("precision")
"""The arithmetic of the graph being read (its input's type, or the coarser type of a Cast on the way)."""


def _error(x: _Affine) -> tuple[np.ndarray, np.ndarray]:
    """``x``'s execution error ``(E, e)`` (``execution``), zeros for an exact value."""
    if x.E is None or x.e is None:
        return execution.exact(*x.A.shape)
    return x.E, x.e


def _rounded(A: np.ndarray, c: np.ndarray, E: np.ndarray, e: np.ndarray, shape: tuple[int, ...], base: int,
             ops: int = 1) -> _Affine:
    """The affine value ``A base + c`` computed element-wise from a value with error ``(E, e)``: ``ops`` more
    roundings."""
    return _Affine(A, c, shape, base, *execution.elementwise(A, c, E, e, _PRECISION.get(), ops))


@contextmanager
def _naming(path: str | Path) -> Iterator[None]:
    """Every ``OnnxError`` raised inside names the model file first."""
    try:
        yield
    except OnnxError as exc:
        if str(exc).startswith(f"{path}: "):
            raise
        raise OnnxError(f"{path}: {exc}") from None


def _read_model(path: str | Path) -> onnx.ModelProto:
    """Load the model (a regular file of at most ``MAX_DATA_BYTES``) with its external data resolved strictly
    inside the model's folder."""
    path = Path(path)
    data = read_bytes(path, OnnxError, MAX_DATA_BYTES)
    try:
        model = onnx.load_model_from_string(data)
    except Exception as exc:  # protobuf's DecodeError and onnx's own errors, without a common base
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
        return _initializer(attrs["value"], f"Constant node {node.name!r}: value")
    for key, dtype in (("value_float", np.float32), ("value_floats", np.float32),
                       ("value_int", np.int64), ("value_ints", np.int64)):
        if key in attrs:
            return np.array(attrs[key], dtype=dtype)
    raise OnnxError(f"Constant node {node.name!r}: unsupported value attribute {sorted(attrs)}")


_MAX_RANK = 64  # numpy's limit on dimensions


def _integers(extra: np.ndarray, what: str, label: str) -> list[int]:
    """The entries of a constant shape or axes argument, which ONNX defines as integers (at most ``_MAX_RANK``)."""
    extra = np.asarray(extra)
    if extra.dtype.kind not in "iu" or extra.size > _MAX_RANK:
        raise OnnxError(f"{label}: its {what} must be at most {_MAX_RANK} integers, got {extra.size} of {extra.dtype}")
    return [int(v) for v in extra.reshape(-1)]


def _new_shape(op: str, shape: tuple[int, ...], attrs: dict, extra: np.ndarray | None, label: str) -> tuple[int, ...]:
    """Shape after a shape-only node (the batch dimension is 1); malformed arguments raise ``OnnxError``."""
    rank = len(shape)
    if op == "Identity":
        return shape
    if op == "Flatten":
        axis = _int_attr(attrs, "axis", 1, label)
        if not -rank <= axis <= rank:
            raise OnnxError(f"{label}: axis {axis} is out of range for rank {rank}")
        axis %= rank + 1
        return (math.prod(shape[:axis]), math.prod(shape[axis:]))
    if op == "Reshape":
        if extra is None:
            raise OnnxError(f"{label}: needs the target shape as its second input")
        target = _integers(extra, "target shape", label)
        if any(v < -1 for v in target) or target.count(-1) > 1 or any(v == 0 and i >= rank for i, v in
                                                                      enumerate(target)):
            raise OnnxError(f"{label}: invalid target shape {target} for shape {shape}")
        out = [shape[i] if v == 0 and not attrs.get("allowzero", 0) else v for i, v in enumerate(target)]
        if out.count(-1) == 1:
            known = math.prod(v for v in out if v != -1)
            out[out.index(-1)] = math.prod(shape) // known if known else 0
        if math.prod(out) != math.prod(shape):
            raise OnnxError(f"{label}: cannot reshape {shape} to {target}")
        return tuple(out)
    axes = attrs.get("axes") if extra is None else _integers(extra, "axes", label)
    if axes is not None and (not isinstance(axes, (list, tuple)) or len(axes) > _MAX_RANK
                             or not all(isinstance(a, int) for a in axes)):
        raise OnnxError(f"{label}: 'axes' must be a list of integers")
    if op == "Squeeze":
        if axes is None:
            return tuple(d for d in shape if d != 1)
        if any(not -rank <= a < rank or shape[a] != 1 for a in axes):
            raise OnnxError(f"{label}: cannot squeeze axes {list(axes)} of shape {shape}")
        axes = {a % rank for a in axes}
        return tuple(d for i, d in enumerate(shape) if i not in axes)
    if axes is None:
        raise OnnxError(f"{label}: needs 'axes'")
    out_rank = rank + len(axes)
    if any(not -out_rank <= a < out_rank for a in axes) or out_rank > _MAX_RANK:
        raise OnnxError(f"{label}: axes {list(axes)} are out of range for rank {out_rank}")
    axes = sorted(a % out_rank for a in axes)
    out = list(shape)
    for a in axes:
        out.insert(a, 1)
    return tuple(out)


def load_onnx(path: str | Path) -> Network:
    """Extract the feed-forward network of an ONNX file; anything else raises ``OnnxError`` naming the file and
    the node."""
    path = Path(path)
    model = _read_model(path)
    with _naming(path):
        return _extract(model)[0]


_INTEGERS = {TensorProto.INT64, TensorProto.INT32, TensorProto.INT16, TensorProto.INT8, TensorProto.UINT8}


def _initializer(tensor: TensorProto, what: str = "") -> np.ndarray:
    """A constant tensor as an array (float64, or int64 for integer types), its size checked before it is
    allocated; one holding no data, or data of the wrong size or type, raises ``OnnxError``."""
    what = what or f"initializer {tensor.name!r}"
    _tensor_bytes(tensor)
    try:
        array = numpy_helper.to_array(tensor)
    except Exception as exc:  # numpy and onnx raise ValueError, TypeError, KeyError... for malformed data
        raise OnnxError(f"{what} is malformed ({_first_line(exc)})") from None
    if array.dtype.kind not in "biuf":
        raise OnnxError(f"{what} has data type {array.dtype}; only numbers are supported")
    return array.astype(np.int64) if tensor.data_type in _INTEGERS else array.astype(np.float64)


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
        node = producer.get(node.input[0]) if node.input else None
    if node is None or node.op_type != "ArgMax" or not node.input or _attrs(node).get("axis", 0) not in (1, -1):
        return model
    scores = node.input[0]
    elem = next((v.type.tensor_type.elem_type for v in graph.value_info if v.name == scores),
                graph.input[0].type.tensor_type.elem_type if graph.input else TensorProto.FLOAT)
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
    errors: list[tuple[np.ndarray, np.ndarray]] = []
    _PRECISION.set(_PRECISIONS.get(inp.type.tensor_type.elem_type, execution.FLOAT32))

    for node in graph.node:
        label = f"node {(node.name or (node.output[0] if node.output else ''))[:100]!r} ({node.op_type[:100]})"
        if node.domain not in ("", "ai.onnx"):
            raise OnnxError(f"unsupported op {node.domain[:100]}.{node.op_type[:100]} in {label}")
        if not node.output or not node.output[0]:
            raise OnnxError(f"{label} has no output")
        args = []
        for name in node.input:
            if name and name not in values:
                raise OnnxError(f"{label} reads {name[:100]!r}, which no earlier node produces")
            args.append(values[name] if name else None)
        values[node.output[0]] = _evaluate(node, args, opset, label, layers, activations, errors)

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
    errors.append(_error(result))
    try:
        return Network.from_layers(layers, activations, errors), name
    except ValueError as exc:
        raise OnnxError(str(exc)) from None


def _evaluate(node: onnx.NodeProto, args: list, opset: int, label: str, layers: list[tuple[np.ndarray, np.ndarray]],
              activations: list[str], errors: list[tuple[np.ndarray, np.ndarray]]
              ) -> np.ndarray | _Affine | _Monotone | _RowScalar:
    """One node's value: a folded constant (``_fold``), a step of the decision-preserving tail (``_tail``) or of
    the pending affine layer (``_apply``).

    The graph is untrusted input: numpy's errors on its constants and attributes (a ``ValueError``, ``TypeError``,
    ``IndexError`` or ``ArithmeticError`` that no check above caught) are refused as ``OnnxError`` naming the
    node, and overflow ends in a one-line error (non-finite weights) rather than a printed warning.
    """
    _check_arity(node.op_type, args, label)
    first = args[0] if args else None
    try:
        with np.errstate(all="ignore"):
            if any(isinstance(a, _Monotone | _RowScalar) for a in args) or (
                    isinstance(first, _Affine) and node.op_type in _TAIL_STARTS):
                return _tail(node, args, opset, label)
            if args and all(isinstance(a, np.ndarray) for a in args):
                return _fold(node, args, label)
            return _apply(node, args, opset, label, layers, activations, errors)
    except OnnxError:
        raise
    except (ValueError, TypeError, IndexError, ArithmeticError) as exc:
        raise OnnxError(f"{label}: cannot be evaluated ({_first_line(exc)})") from None


_INPUTS_READ = {**dict.fromkeys(("Shape", "Cast", "Dropout", "Concat", *_SHAPE_OPS, *_ACTIVATIONS, *_TAIL_STARTS), 1),
                **dict.fromkeys(("Reshape", "Gather", "MatMul", "Gemm", *_ARITH_OPS), 2), "BatchNormalization": 5}
"""The inputs each op needs at least (an op not listed is refused further on, or needs none: Constant)."""


def _check_arity(op: str, args: list, label: str) -> None:
    """Refuse a node without the inputs its op reads (an absent input is ``None``)."""
    need = _INPUTS_READ.get(op, 0)
    if len(args) < need or any(a is None for a in args[:need]):
        raise OnnxError(f"{label}: expected {need} inputs, got {sum(a is not None for a in args)}")


def _check_elements(count: int, label: str, what: str = "its result") -> None:
    """Refuse, before it is computed, a tensor of more than ``MAX_ELEMENTS`` elements."""
    if count > MAX_ELEMENTS:
        raise OnnxError(f"{label}: {what} would have {count} elements; at most {MAX_ELEMENTS} are supported")


def _int_attr(attrs: dict, key: str, default: int | None, label: str) -> int | None:
    value = attrs.get(key, default)
    if value is not None and (not isinstance(value, int) or isinstance(value, bool)):
        raise OnnxError(f"{label}: attribute {key!r} must be an integer, got {value!r}"[:300])
    return value


def _float_attr(attrs: dict, key: str, default: float, label: str) -> float:
    value = attrs.get(key, default)
    if not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isfinite(value):
        raise OnnxError(f"{label}: attribute {key!r} must be a finite number, got {value!r}"[:300])
    return float(value)


def _axis(attrs: dict, rank: int, label: str, default: int = 0) -> int:
    axis = _int_attr(attrs, "axis", default, label)
    if not -max(rank, 1) <= axis < max(rank, 1):
        raise OnnxError(f"{label}: axis {axis} is out of range for rank {rank}")
    return axis % max(rank, 1)


def _fold(node: onnx.NodeProto, args: list[np.ndarray], label: str) -> np.ndarray:
    """A node whose inputs are all constants, evaluated: shape arithmetic of exporters and constant maths.

    Every result's size is checked before it is computed (``MAX_ELEMENTS``: 40 ``Concat(c, c)`` would otherwise
    double a constant 40 times), its inputs are checked as ONNX defines them (integer indices in range, matching
    shapes), and a non-finite float result is refused; each problem raises ``OnnxError`` naming the node.
    """
    out = _fold_op(node.op_type, args, _attrs(node), label)
    if out.dtype.kind == "f" and not np.all(np.isfinite(out)):
        raise OnnxError(f"{label}: its constant result is not finite (overflow or division by zero)")
    return out


def _fold_op(op: str, args: list[np.ndarray], attrs: dict, label: str) -> np.ndarray:
    first = args[0] if args else None
    if op == "Shape":
        return _shape_of(first.shape, attrs, label)
    if op == "Gather":
        data, indices = args
        if indices.dtype.kind not in "iu":
            raise OnnxError(f"{label}: indices must be integers, got {indices.dtype}")
        axis = _axis(attrs, data.ndim, label)
        if data.ndim == 0:
            raise OnnxError(f"{label}: cannot gather from a scalar")
        dim = data.shape[axis]
        if indices.size and not (-dim <= indices.min() and indices.max() < dim):
            raise OnnxError(f"{label}: an index is out of range for dimension {axis} of size {dim}")
        _check_elements(indices.size * (data.size // max(dim, 1)), label)
        return np.asarray(np.take(data, indices, axis=axis))
    if op == "Concat":
        parts = [np.atleast_1d(a) for a in args]
        axis = _axis(attrs, parts[0].ndim, label)
        if any(p.ndim != parts[0].ndim or p.shape[:axis] + p.shape[axis + 1:] != parts[0].shape[:axis]
               + parts[0].shape[axis + 1:] for p in parts):
            raise OnnxError(f"{label}: inputs of shapes {[p.shape for p in parts]} do not concatenate on axis {axis}")
        _check_elements(sum(p.size for p in parts), label)
        return np.concatenate(parts, axis=axis)
    if op == "Cast":
        to = _int_attr(attrs, "to", None, label)
        if to not in _FLOATS and to not in _INTEGERS:
            raise OnnxError(f"{label}: unsupported 'to' type {to!r} for a constant")
        return first.astype(helper.tensor_dtype_to_np_dtype(to))
    if op in _SHAPE_OPS:
        return first.reshape(_new_shape(op, first.shape, attrs, args[1] if len(args) > 1 else None, label))
    if op in _ARITH_OPS:
        a, b = args
        _check_elements(math.prod(_broadcast(label, a.shape, b.shape)), label)
        if op == "Div" and a.dtype.kind in "iu" and b.dtype.kind in "iu":  # ONNX: truncated towards zero
            if np.any(b == 0):
                raise OnnxError(f"{label}: integer division by zero")
            return np.where((a % b != 0) & ((a < 0) != (b < 0)), a // b + 1, a // b)
        return {"Add": np.add, "Sub": np.subtract, "Mul": np.multiply, "Div": np.divide}[op](a, b)
    if op in _ACTIVATIONS:
        return _ON_CONSTANTS[op](first.astype(np.float64))
    raise OnnxError(f"unsupported op {op} on constants in {label}")


def _shape_of(shape: tuple[int, ...], attrs: dict, label: str) -> np.ndarray:
    start, end = _int_attr(attrs, "start", 0, label), _int_attr(attrs, "end", None, label)
    return np.array(shape[start:end], dtype=np.int64)


def _apply(node: onnx.NodeProto, args: list, opset: int, label: str, layers: list[tuple[np.ndarray, np.ndarray]],
           activations: list[str], errors: list[tuple[np.ndarray, np.ndarray]]) -> np.ndarray | _Affine:
    """A node with an input-dependent input (an ``_Affine``): composed into the pending layer, or closing it."""
    op, attrs = node.op_type, _attrs(node)
    first = args[0] if args else None
    if op == "Constant":
        return _constant_node(node)
    if op == "Shape":
        return _shape_of(first.shape, attrs, label)
    if op == "Cast" and isinstance(first, _Affine) and attrs.get("to") in _FLOATS:
        coarser = _PRECISIONS[attrs["to"]]
        if coarser.unit > _PRECISION.get().unit:
            _PRECISION.set(coarser)
            return _rounded(first.A, first.c, *_error(first), first.shape, first.base)
        return first
    if op in _CONSTANT_OPS:
        raise OnnxError(f"unsupported op {op} on an input-dependent tensor in {label}")
    if op in _SHAPE_OPS and isinstance(first, _Affine):
        return _Affine(first.A, first.c, _reshaped(op, first.shape, attrs, args, label), first.base, first.E, first.e)
    if op in _ARITH_OPS:
        return _arith(op, args, label)
    if op in _ACTIVATIONS and isinstance(first, _Affine):
        if first.base != len(layers):
            raise OnnxError(f"{label}: its input skips an activation; only a chain of layers is supported")
        _check_elements(len(first.c) ** 2, label, f"the identity map of its {len(first.c)} units")
        layers.append((first.A, first.c))
        errors.append(_error(first))
        activations.append(_ACTIVATIONS[op])
        m = len(first.c)
        return _Affine(np.eye(m), np.zeros(m), first.shape, len(layers),
                       *execution.activation_output(_ACTIVATIONS[op], m, _PRECISION.get()))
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
    new = _new_shape(op, shape, attrs, _shape_argument(args, label), label)
    if math.prod(new) != math.prod(shape) or any(d < 1 for d in new):
        raise OnnxError(f"{label}: cannot reshape {shape} to {new}")
    return new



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
        return _Monotone(_Affine(m.value.A, m.value.c, shape, m.value.base, m.value.E, m.value.e), m.source, label)

    if op == "Cast" and attrs.get("to") in _FLOATS and isinstance(first, _Monotone | _RowScalar):
        return first
    if op in _SHAPE_OPS and isinstance(first, _Monotone):
        return with_shape(first, _reshaped(op, first.value.shape, attrs, args, label))
    if op in _SHAPE_OPS and isinstance(first, _RowScalar):
        return _RowScalar(_reshaped(op, first.shape, attrs, args, label), label)
    if op in ("Softmax", "LogSoftmax") and scores(first, 0) is not None:
        m = scores(first, 0)
        shape = m.value.shape
        axis = _axis(attrs, len(shape), label, -1 if opset >= 13 else 1)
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
        return _Monotone(_Affine(m.value.A, m.value.c, shape, m.value.base, m.value.E, m.value.e), m.source, label)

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
        axes = None if given is None or given.size == 0 else _integers(given, "axes", label)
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


def _arith(op: str, args: list, label: str) -> _Affine:
    a, b = args
    if isinstance(a, _Affine) and isinstance(b, _Affine):
        if op not in ("Add", "Sub") or a.base != b.base or a.shape != b.shape:
            raise OnnxError(f"unsupported op {op} of two input-dependent tensors in {label}")
        sign = 1.0 if op == "Add" else -1.0
        (ea, va), (eb, vb) = _error(a), _error(b)
        return _rounded(a.A + sign * b.A, a.c + sign * b.c, ea + eb, va + vb, a.shape, a.base)
    value, const, value_first = (a, b, True) if isinstance(a, _Affine) else (b, a, False)
    shape = _broadcast(label, value.shape, const.shape)
    if math.prod(shape) != len(value.c):
        raise OnnxError(f"{label}: constant of shape {const.shape} broadcasts {value.shape} to {shape}")
    k = np.broadcast_to(const.astype(np.float64), shape).reshape(-1)
    E, e = _error(value)
    if op == "Add":
        return _rounded(value.A, value.c + k, E, e, shape, value.base)
    if op == "Sub":
        if value_first:
            return _rounded(value.A, value.c - k, E, e, shape, value.base)
        return _rounded(-value.A, k - value.c, E, e, shape, value.base)
    if op == "Div":
        if not value_first:
            raise OnnxError(f"unsupported op Div of a constant by an input-dependent tensor in {label}")
        if np.any(k == 0):
            raise OnnxError(f"{label}: division by zero")
        k = 1.0 / k
    return _rounded(value.A * k[:, None], value.c * k, *execution.scaled(k, E, e), shape, value.base)


def _batch_norm(args: list, attrs: dict, label: str) -> _Affine:
    """Inference-mode batch normalisation over the features: ``scale * (x - mean) / sqrt(var + eps) + bias``."""
    value, *params = args
    m = len(value.c)
    per_feature = len(params) == 4 and all(isinstance(p, np.ndarray) and p.size == m for p in params)
    if len(value.shape) < 2 or value.shape[1] != m or not per_feature:
        raise OnnxError(f"{label}: only constant per-feature normalisation of a vector of shape (1, m) is supported")
    scale, bias, mean, var = (p.reshape(-1) for p in params)
    k = scale / np.sqrt(var + _float_attr(attrs, "epsilon", 1e-5, label))
    # onnxruntime may subtract, divide, multiply and add in turn: four roundings, charged on the largest of the
    # magnitudes involved (the centred value's, bounded through |value| + |mean|)
    E, e = execution.scaled(k, *_error(value))
    wide = _Affine(value.A * k[:, None], (np.abs(value.c) + np.abs(mean)) * np.abs(k) + np.abs(bias), value.shape,
                   value.base)
    E, e = execution.elementwise(wide.A, wide.c, E, e, _PRECISION.get(), 4)
    return _Affine(value.A * k[:, None], (value.c - mean) * k + bias, value.shape, value.base, E, e)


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
    alpha, beta = _float_attr(attrs, "alpha", 1.0, label), _float_attr(attrs, "beta", 1.0, label)
    k = weight.shape[1]
    _check_elements(k * a.A.shape[1], label, "its composed weights")
    try:
        bias = np.zeros(k) if c is None else beta * np.broadcast_to(c, (1, k)).reshape(-1)
    except ValueError:
        raise OnnxError(f"{label}: bias of shape {c.shape} does not fit {k} outputs") from None
    w = alpha * weight.T
    E, e = execution.product(w, bias, a.A, a.c, *_error(a), _PRECISION.get(), extra=2)
    return _Affine(w @ a.A, w @ a.c + bias, (1, k), a.base, E, e)


def _matmul(args: list, label: str) -> _Affine:
    a, b = args
    if not isinstance(a, _Affine) or not isinstance(b, np.ndarray):
        raise OnnxError(f"{label}: only input @ constant weights is supported")
    m = len(a.c)
    if a.shape[-1] != m or b.ndim not in (1, 2) or b.shape[0] != m:
        raise OnnxError(f"{label}: cannot multiply an input of shape {a.shape} by weights of shape {b.shape}")
    weight = b.reshape(m, -1)
    _check_elements(weight.shape[1] * a.A.shape[1], label, "its composed weights")
    shape = a.shape[:-1] + ((weight.shape[1],) if b.ndim == 2 else ())
    E, e = execution.product(weight.T, None, a.A, a.c, *_error(a), _PRECISION.get())
    return _Affine(weight.T @ a.A, weight.T @ a.c, shape or (1,), a.base, E, e)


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
    model = _read_model(path)
    with _naming(path):
        return _runner(model)[0]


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
    with _naming(path):
        return _check(path, model, net, lower, upper, points, seed, rtol)


CHECK_ROWS = 1 << 20  # points compared per chunk in ``check_against_onnxruntime``: bounds its memory on large sets


def _check(path: str | Path, model: onnx.ModelProto, net: Network, lower: np.ndarray, upper: np.ndarray,
           points: int, seed: int, rtol: float) -> float:
    """``check_against_onnxruntime`` on the loaded ``model``, the points compared ``CHECK_ROWS`` at a time."""
    model = _with_output(model, _extract(model)[1])
    lower = np.atleast_2d(np.asarray(lower, dtype=np.float64))
    upper = np.atleast_2d(np.asarray(upper, dtype=np.float64))
    rng = np.random.default_rng(seed)
    u = rng.random((points, lower.shape[1]))
    count = len(lower) * (3 + points)  # corners, centres, then ``points`` random points per box, box after box
    run, batched = _runner(model)
    chosen = np.sort(rng.choice(count, MAX_UNBATCHED, replace=False)) if not batched and count > MAX_UNBATCHED \
        else None
    inp, _ = _graph_input(model)
    dtype = _NUMPY_DTYPES.get(inp.type.tensor_type.elem_type, np.float64)
    total = count if chosen is None else len(chosen)
    difference, scale = 0.0, 1.0
    for start in range(0, total, CHECK_ROWS):
        index = np.arange(start, min(total, start + CHECK_ROWS)) if chosen is None else chosen[start:start + CHECK_ROWS]
        x = _check_points(lower, upper, u, index).astype(dtype).astype(np.float64)
        expected = net.forward(x)
        got = run(x)
        if got.shape != expected.shape:
            raise OnnxError(f"{path}: onnxruntime gives {got.shape[1]} outputs, the extracted network "
                            f"{net.output_size}")
        difference = max(difference, float(np.max(np.abs(got - expected))))
        scale = max(scale, float(np.max(np.abs(expected))))
    error = difference / scale
    if not error <= rtol:
        raise OnnxError(f"{path}: the extracted network disagrees with onnxruntime "
                        f"(max relative error {error:.3g} > {rtol:g}); refusing to verify it")
    return error


def _check_points(lower: np.ndarray, upper: np.ndarray, u: np.ndarray, index: np.ndarray) -> np.ndarray:
    """The check's points number ``index``: the lower corners, the upper corners and the centres of the B boxes
    (0 to 3B - 1), then box ``b``'s random point ``k`` (``lower + (upper - lower) * u[k]``) at 3B + b * len(u) + k."""
    boxes = len(lower)
    x = np.empty((len(index), lower.shape[1]))
    for part, values in enumerate((lower, upper, (lower + upper) / 2)):
        at = (index >= part * boxes) & (index < (part + 1) * boxes)
        x[at] = values[index[at] - part * boxes]
    at = index >= 3 * boxes
    box, k = np.divmod(index[at] - 3 * boxes, len(u)) if len(u) else (index[at], index[at])
    x[at] = lower[box] + (upper[box] - lower[box]) * u[k]
    return x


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
