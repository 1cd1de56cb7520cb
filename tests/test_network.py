import numpy as np
import pytest
import torch

from crop_verify.network import Network, random_network

SIZES = [4, 6, 5, 3]


def _x(k=50, seed=1):
    return np.random.default_rng(seed).uniform(-3, 3, size=(k, SIZES[0]))


def _reference(net, x):
    funcs = {"relu": lambda h: np.maximum(h, 0), "tanh": np.tanh, "sigmoid": lambda h: 1 / (1 + np.exp(-h))}
    h = x
    for i, (w, b) in enumerate(zip(net.weights, net.biases)):
        h = h @ w.T + b
        if i < len(net.activations):
            h = funcs[net.activations[i]](h)
    return h


def test_default_is_all_relu_and_keeps_old_constructors():
    net = random_network(SIZES)
    assert net.activations == ("relu", "relu") and net.is_relu
    again = Network(net.weights, net.biases)
    assert again.activations == ("relu", "relu")
    assert Network.from_layers([(np.ones((2, 3)), np.zeros(2))]).activations == ()


@pytest.mark.parametrize("acts", [("tanh", "sigmoid"), ("sigmoid", "relu"), ("tanh", "tanh")])
def test_forward_and_to_torch_per_activation(acts):
    net = random_network(SIZES, seed=3, activations=acts)
    assert net.activations == acts and not net.is_relu
    x = _x()
    np.testing.assert_allclose(net.forward(x), _reference(net, x), rtol=1e-12, atol=1e-12)
    with torch.no_grad():
        np.testing.assert_allclose(net.to_torch()(torch.from_numpy(x)).numpy(), net.forward(x), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(Network.from_torch(net.to_torch()).forward(x), net.forward(x), rtol=1e-12)


def test_sigmoid_is_stable_far_out():
    net = Network((np.array([[1.0]]), np.array([[1.0]])), (np.zeros(1), np.zeros(1)), ("sigmoid",))
    y = net.forward(np.array([[-1000.0], [0.0], [1000.0]]))
    np.testing.assert_allclose(y[:, 0], [0.0, 0.5, 1.0])


@pytest.mark.parametrize("acts, message", [(("relu",), "1 activations for 2 hidden layers"),
                                           (("relu", "gelu"), "unknown activation 'gelu'")])
def test_bad_activations_are_refused(acts, message):
    net = random_network(SIZES)
    with pytest.raises(ValueError, match=message):
        Network(net.weights, net.biases, acts)


def test_from_torch_reads_tanh_sigmoid_and_skips_identities():
    torch.manual_seed(0)
    module = torch.nn.Sequential(torch.nn.Flatten(), torch.nn.Linear(4, 6), torch.nn.Tanh(), torch.nn.Dropout(0.1),
                                 torch.nn.Sequential(torch.nn.Linear(6, 5, bias=False), torch.nn.Sigmoid()),
                                 torch.nn.Identity(), torch.nn.Linear(5, 3)).eval()
    net = Network.from_torch(module)
    assert net.activations == ("tanh", "sigmoid") and net.layer_sizes == (4, 6, 5, 3)
    x = _x()
    with torch.no_grad():
        expected = module(torch.from_numpy(x).float()).double().numpy()
    np.testing.assert_allclose(net.forward(x), expected, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("layers, message", [
    ([torch.nn.Linear(4, 3), torch.nn.ELU(), torch.nn.Linear(3, 2)], r"unsupported module '1' \(ELU\)"),
    ([torch.nn.Linear(4, 3), torch.nn.Linear(3, 2)], "follows another Linear"),
    ([torch.nn.Tanh(), torch.nn.Linear(4, 2)], "does not follow a Linear"),
    ([torch.nn.Linear(4, 3), torch.nn.ReLU(), torch.nn.ReLU(), torch.nn.Linear(3, 2)], "does not follow a Linear"),
    ([torch.nn.Linear(4, 3), torch.nn.ReLU()], "start and end with a Linear"),
])
def test_from_torch_refuses_other_structures(layers, message):
    with pytest.raises(ValueError, match=message):
        Network.from_torch(torch.nn.Sequential(*layers))


def test_large_batches_are_computed_in_chunks_with_the_same_result(monkeypatch):
    import crop_verify.network as network

    net = random_network(SIZES, activations=("tanh", "relu"))
    x = _x(23)
    whole = net.forward(x)
    monkeypatch.setattr(network, "FORWARD_ROWS", 5)
    np.testing.assert_array_equal(net.forward(x), whole)
