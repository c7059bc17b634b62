"""The agent: an actor that scores every pixel of every view and, for stage 2, a critic.

The actor's scores over all R x S views, flattened, are the stage 1 values and, times
`logit_scale`, the stage 2 logits; invalid actions are masked out (policy/sampling.py). The critic
is a second UNet with tanh over all its maps and one linear layer: the value of the observation.

    agent = Agent(UNetConfig(width=8, depth=3), maps.n_actions, logit_scale=10.0)
    action, logprob, entropy, value = agent.get_action_and_value(views)
"""
import torch
import torch.nn as nn

from .maps import MultiViews
from .sampling import MaskedCategorical
from .unet import UNet, UNetConfig


def action_scores(unet: nn.Module, views) -> torch.Tensor:
    """Per-pixel scores of all views -> (B, A): of Views (B, R, S, C, H, W), (B, R*S*H*W); of
    MultiViews, each primitive's views scored by its head of the UNet, one after the other."""
    if isinstance(views, MultiViews):
        return torch.cat([unet(v.images.flatten(0, 2))[:, k].reshape(v.images.shape[0], -1)
                          for k, v in enumerate(views.per_primitive)], dim=1)
    return unet(views.images.flatten(0, 2)).reshape(views.images.shape[0], -1)


class Critic(nn.Module):
    """A UNet over all R x S views, tanh, one linear layer: the value of the observation."""

    def __init__(self, unet: nn.Module, n_actions: int):
        super().__init__()
        self.unet, self.head = unet, nn.Linear(n_actions, 1)

    def forward(self, views) -> torch.Tensor:  # views of B observations -> (B,)
        return self.head(torch.tanh(action_scores(self.unet, views)))[:, 0]


class Agent(nn.Module):
    """`actor` (a UNet) and, with `critic=True`, `critic` (a Critic), as the checkpoints store them."""

    def __init__(self, unet: UNetConfig, n_actions: int, logit_scale: float = 1.0, critic: bool = True):
        super().__init__()
        self.logit_scale = float(logit_scale)
        self.actor = UNet(unet)
        self.critic = Critic(UNet(unet), n_actions) if critic else None

    def scores(self, views) -> torch.Tensor:
        """(B, A) the actor's score of every action of `views` (valid or not)."""
        return action_scores(self.actor, views)

    def distribution(self, views, valid: torch.Tensor | None = None) -> MaskedCategorical:
        """softmax(logit_scale x score) over the valid actions (`valid` (B, A), default the views')."""
        return MaskedCategorical(self.logit_scale * self.scores(views),
                                 views.flat_valid if valid is None else valid)

    def get_value(self, views) -> torch.Tensor:
        return self.critic(views)

    def get_action_and_value(self, views, action: torch.Tensor | None = None,
                             generator: torch.Generator | None = None, valid: torch.Tensor | None = None):
        """(action, log-probability, entropy, value); samples the action (with `generator`) unless given."""
        dist = self.distribution(views, valid)
        if action is None:
            action = dist.sample(generator)
        return action, dist.log_prob(action), dist.entropy(), self.get_value(views)
