"""ONNX memory bombs are refused with one line before anything big is allocated."""

import resource
from pathlib import Path

import numpy as np
import pytest
from onnx import TensorProto, helper, numpy_helper

from crop_verify.onnx_io import MAX_ELEMENTS, MAX_INPUTS, OnnxError, load_onnx


def _save(path, nodes, inits, dims):
    graph = helper.make_graph(nodes, "g", [helper.make_tensor_value_info("x", TensorProto.FLOAT, dims)],
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, None)], inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)])
    path.write_bytes(model.SerializeToString())
    return path


def _external(tmp_path, dims, **entries):
    w = numpy_helper.from_array(np.ones((2, 2), np.float32), "W")
    del w.dims[:]
    w.dims.extend(dims)
    w.data_location = TensorProto.EXTERNAL
    w.ClearField("raw_data")
    for key, value in {"location": "w.bin", **entries}.items():
        entry = w.external_data.add()
        entry.key, entry.value = key, str(value)
    (tmp_path / "w.bin").write_bytes(np.ones((2, 2), np.float32).tobytes())
    return _save(tmp_path / "m.onnx", [helper.make_node("MatMul", ["x", "W"], ["y"])], [w], [None, 2])


def _address_space() -> int:
    """Bytes of address space this process maps now (Linux), 0 where unknown."""
    try:
        status = Path("/proc/self/status").read_text()
    except OSError:
        return 0
    return next((int(line.split()[1]) * 1024 for line in status.splitlines() if line.startswith("VmSize:")), 0)


@pytest.fixture
def small_memory():
    """Allow the test 2 GiB more address space than the process has, so that a bomb fails instead of swapping."""
    soft, hard = resource.getrlimit(resource.RLIMIT_AS)
    cap = _address_space() + (2 << 30)
    if hard != resource.RLIM_INFINITY:
        cap = min(cap, hard)
    resource.setrlimit(resource.RLIMIT_AS, (cap, hard))
    yield
    resource.setrlimit(resource.RLIMIT_AS, (soft, hard))


@pytest.mark.parametrize("entries, dims, message", [
    ({"length": 10 ** 15}, [2, 2], "the file is shorter than the data it should hold"),
    ({"offset": 10 ** 15}, [2, 2], "the file is shorter"),
    ({"length": 12}, [2, 2], "12 bytes for a tensor of 16 bytes"),
    ({"length": "lots"}, [2, 2], "offset and length must be integers"),
    ({"offset": -4}, [2, 2], "negative offset or length"),
    ({}, [10 ** 6, 10 ** 6], f"declares {10 ** 12} elements; at most {MAX_ELEMENTS}"),
])
def test_external_data_bombs(tmp_path, small_memory, entries, dims, message):
    with pytest.raises(OnnxError, match=message) as err:
        load_onnx(_external(tmp_path, dims, **entries))
    assert "\n" not in str(err.value)


def test_the_external_data_of_the_right_length_still_loads(tmp_path):
    assert load_onnx(_external(tmp_path, [2, 2], length=16)).layer_sizes == (2, 2)


@pytest.mark.parametrize("dims", [[None, 10 ** 7], [1, 5000], [None, 100, 100]])
def test_a_huge_declared_input_is_refused_before_its_identity_map(tmp_path, small_memory, dims):
    path = _save(tmp_path / "m.onnx", [helper.make_node("Relu", ["x"], ["y"])], [], dims)
    with pytest.raises(OnnxError, match=f"values per point; at most {MAX_INPUTS}"):
        load_onnx(path)


def test_an_initializer_declaring_more_than_it_holds_is_one_line(tmp_path, small_memory):
    w = numpy_helper.from_array(np.ones((2, 2), np.float32), "W")
    del w.dims[:]
    w.dims.extend([30000, 30000])  # 9e8 elements declared, 16 bytes held
    path = _save(tmp_path / "m.onnx", [helper.make_node("MatMul", ["x", "W"], ["y"])], [w], [None, 2])
    with pytest.raises(OnnxError, match="initializer 'W' is malformed|declares"):
        load_onnx(path)
