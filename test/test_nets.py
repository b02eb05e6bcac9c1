"""intrinsic_reward.nets.MLP's written-out chain rule against autograd, every activation."""
import pytest
import torch

from intrinsic_reward.nets import ACTIVATIONS, mlp

torch.set_num_threads(1)


@pytest.mark.parametrize("activation", sorted(ACTIVATIONS))
@pytest.mark.parametrize("output_activation", [None, "Tanh"])
def test_mlp_backward_equals_autograd(activation, output_activation):
    torch.manual_seed(0)
    net = mlp([5, 16, 16, 3], activation, output_activation)
    x = torch.randn(32, 5, requires_grad=True)
    grad_out = torch.randn(32, 3)
    out = net(x)
    expected = torch.autograd.grad(out, [*net.parameters(), x], grad_out)
    with torch.no_grad():
        kept_out, kept = net.forward_keeping(x.detach())
        grads, grad_x = net.backward(kept, grad_out, input_grad=True)
    assert torch.equal(kept_out, out.detach())
    assert len(grads) == len(list(net.parameters()))
    for mine, theirs in zip([*grads, grad_x], expected):
        assert mine.shape == theirs.shape
        torch.testing.assert_close(mine, theirs, rtol=1e-5, atol=1e-6)
    assert net.backward(kept, grad_out, parameters=False, input_grad=True)[0] is None
