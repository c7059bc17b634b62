"""A categorical distribution over the flattened R*S*H*W action maps, restricted to valid actions.

Invalid actions get the most negative finite logit, so they have probability exactly 0, are never
sampled, and add nothing to the entropy (0 * finite = 0, where -inf would give NaN).
"""
import torch
from torch.distributions import Categorical


class MaskedCategorical:
    """logits (B, A) and mask (B, A) bool -> sample, log_prob, entropy, argmax, probs."""

    def __init__(self, logits: torch.Tensor, mask: torch.Tensor):
        if logits.shape != mask.shape or logits.ndim != 2:
            raise ValueError(f"logits and mask must both be (B, A), got {tuple(logits.shape)} and "
                             f"{tuple(mask.shape)}")
        mask = mask.bool()
        empty = ~mask.any(dim=1)
        if empty.any():
            raise ValueError(f"observation {int(torch.nonzero(empty)[0])} has no valid action (no cloth "
                             "pixel far enough from the edge): end or reset that episode")
        self.mask = mask
        self.logits = torch.where(mask, logits, torch.finfo(logits.dtype).min)
        self.distribution = Categorical(logits=self.logits)

    @property
    def probs(self) -> torch.Tensor:
        return self.distribution.probs

    def sample(self, generator: torch.Generator | None = None) -> torch.Tensor:
        """(B,) action indices; a seeded `generator` makes the draw reproducible."""
        return torch.multinomial(self.probs, 1, generator=generator)[:, 0]

    def log_prob(self, actions: torch.Tensor) -> torch.Tensor:
        return self.distribution.log_prob(actions)

    def entropy(self) -> torch.Tensor:
        return self.distribution.entropy()

    def argmax(self) -> torch.Tensor:
        """(B,) the most likely valid action of each observation (the greedy / test-time policy)."""
        return self.logits.argmax(dim=1)


def uniform_valid(mask: torch.Tensor) -> MaskedCategorical:
    """The random baseline: every valid action equally likely."""
    return MaskedCategorical(torch.zeros(mask.shape), mask)
