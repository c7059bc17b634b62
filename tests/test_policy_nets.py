"""Masked sampling over the flattened maps, and the UNet's shapes."""
import numpy as np
import pytest
import torch

from policy.sampling import MaskedCategorical, uniform_valid
from policy.unet import UNet, UNetConfig, n_parameters


def test_masked_actions_are_never_drawn_and_have_probability_zero():
    logits = torch.tensor([[5.0, 0.0, 9.0, -1.0, 2.0], [0.0, 0.0, 0.0, 0.0, 0.0]])
    mask = torch.tensor([[True, True, False, True, False], [False, False, False, True, False]])
    dist = MaskedCategorical(logits, mask)
    draws = torch.stack([dist.sample(torch.Generator().manual_seed(k)) for k in range(300)])
    assert mask[0, draws[:, 0]].all() and (draws[:, 1] == 3).all()
    assert (dist.probs[~mask] == 0).all()
    assert torch.exp(dist.log_prob(torch.tensor([2, 0]))).tolist() == [0.0, 0.0]
    assert dist.argmax().tolist() == [0, 3]  # the masked 9.0 is ignored
    assert torch.isfinite(dist.entropy()).all() and dist.entropy()[1] == 0
    expected = torch.log(torch.tensor(3.0))
    torch.testing.assert_close(uniform_valid(mask).entropy()[0], expected)


def test_sampling_frequencies_match_the_softmax():
    logits = torch.tensor([[0.3, -1.2, 1.5, 0.0, 0.7, 2.0]])
    mask = torch.tensor([[True, True, True, False, True, False]])
    dist = MaskedCategorical(logits, mask)
    n = 20000
    draws = torch.multinomial(dist.probs.expand(n, -1), 1, generator=torch.Generator().manual_seed(0))[:, 0]
    counts = torch.bincount(draws, minlength=6).double()
    p = torch.softmax(logits[0, mask[0]], dim=0).double()
    observed = counts[mask[0]]
    chi2 = float(((observed - n * p) ** 2 / (n * p)).sum())
    assert counts[~mask[0]].sum() == 0
    assert chi2 < 16.27  # chi-square, 3 degrees of freedom, p = 0.001
    # and the distribution's own sampler agrees with its probabilities the same way
    own = torch.stack([dist.sample(torch.Generator().manual_seed(k)) for k in range(2000)])[:, 0]
    own_counts = torch.bincount(own, minlength=6).double()[mask[0]]
    assert float(((own_counts - 2000 * p) ** 2 / (2000 * p)).sum()) < 16.27


def test_all_masked_state_raises():
    with pytest.raises(ValueError, match="observation 1 has no valid action"):
        MaskedCategorical(torch.zeros(2, 4), torch.tensor([[True] * 4, [False] * 4]))
    with pytest.raises(ValueError, match="must both be"):
        MaskedCategorical(torch.zeros(2, 4), torch.ones(2, 3, dtype=torch.bool))


def test_unet_shapes_and_view_independence():
    net = UNet(UNetConfig(width=8, depth=3))  # training mode: batch statistics would show
    x = torch.rand(3, 4, 32, 32, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        out = net(x)
        alone = net(x[1:2])
    assert out.shape == (3, 32, 32)
    torch.testing.assert_close(out[1:2], alone, rtol=1e-4, atol=1e-5)  # no batch statistics
    assert n_parameters(UNet(UNetConfig(width=24, depth=4))) == pytest.approx(4.4e6, rel=0.05)
    with pytest.raises(ValueError, match="divisible by 8"):
        net(torch.rand(1, 4, 30, 30))
    with pytest.raises(ValueError, match="in_channels"):
        UNetConfig(width=0)
    x.requires_grad_()
    (grad,) = torch.autograd.grad(UNet(UNetConfig(width=8, depth=3))(x).sum(), x)
    assert np.isfinite(grad.numpy()).all() and grad.abs().sum() > 0
