import pytest
import torch

from pyg_gorela.models.history_encoder import AgentHistoryEncoder


def reference(encoder, history, object_type):
    """The encoder written with its stock modules on [A, C, T] tensors."""
    h = encoder.input(history.transpose(1, 2))
    for block in encoder.blocks:
        inner = torch.relu(block.norm1(block.conv1(h)))
        skip = h if block.skip is None else block.skip(h)
        h = torch.relu(skip + block.norm2(block.conv2(inner)))
    _, last = encoder.gru(h.transpose(1, 2).contiguous())
    return last[0] + encoder.type_embedding(object_type)


def output_and_grads(run, encoder):
    """``run()`` and the gradients of its squared sum w.r.t. ``encoder``."""
    out = run()
    return out, torch.autograd.grad(out.square().sum(), list(encoder.parameters()))


def assert_matches_reference(got, encoder, history, object_type, atol, rtol, grad_atol, grad_rtol):
    out, grads = got
    want, want_grads = output_and_grads(lambda: reference(encoder, history, object_type), encoder)
    torch.testing.assert_close(out, want, atol=atol, rtol=rtol)
    for a, b in zip(grads, want_grads):
        torch.testing.assert_close(a, b, atol=grad_atol, rtol=grad_rtol)


@pytest.mark.parametrize("num_agents", [1, 7])
def test_history_encoder_matches_its_stock_modules(num_agents):
    torch.manual_seed(0)
    encoder = AgentHistoryEncoder(9, 16, num_types=3).double()
    history = torch.randn(num_agents, 50, 9, dtype=torch.double)
    object_type = torch.randint(0, 3, (num_agents,))
    got = output_and_grads(lambda: encoder(history, object_type), encoder)
    assert got[0].shape == (num_agents, 16)
    assert_matches_reference(got, encoder, history, object_type, 1e-12, 0, 1e-12, 0)


@pytest.mark.parametrize("num_agents", [1, 3, 7, 40])
def test_history_encoder_float32_on_two_threads(num_agents):
    # oneDNN's path: float32, 2 threads, 8 CNN channels and an odd batch is
    # where a strided 1x1 channels-last convolution's weight gradient
    # corrupted the heap (this test then crashes the process)
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        torch.manual_seed(0)
        encoder = AgentHistoryEncoder(9, 16, num_types=3)
        history = torch.randn(num_agents, 50, 9)
        object_type = torch.randint(0, 3, (num_agents,))
        for _ in range(3):
            got = output_and_grads(lambda: encoder(history, object_type), encoder)
    finally:
        torch.set_num_threads(threads)
    assert_matches_reference(got, encoder, history, object_type, 1e-5, 1e-5, 1e-4, 1e-4)


def test_history_encoder_rejects_a_wrong_width():
    encoder = AgentHistoryEncoder(9, 16)
    with pytest.raises(
        ValueError,
        match=r"history must have shape \[A, T_h, "
        r"9\], got \[2, 50, 8\]",
    ):
        encoder(torch.zeros(2, 50, 8), torch.zeros(2, dtype=torch.long))
