"""The PPO maths of stage 2: generalised advantage estimation, the clipped loss, reward scaling."""
import math

import numpy as np
import torch


def compute_gae(rewards, values, next_values, terminated, episode_end, gamma, lam):
    """Advantages and returns of one environment's sequence of steps (1-D tensors).

    delta_t = r_t + gamma V(s_{t+1}) (1 - terminated_t) - V(s_t),  A_t = delta_t + gamma lam A_{t+1};
    next_values[t] is V(s_{t+1}) (used unless the step terminated: a truncated episode is
    bootstrapped); the recursion restarts after every episode end."""
    advantages = torch.zeros_like(rewards)
    running = 0.0
    for t in reversed(range(len(rewards))):
        delta = rewards[t] + gamma * next_values[t] * (1.0 - terminated[t]) - values[t]
        running = delta + gamma * lam * (1.0 - episode_end[t]) * running
        advantages[t] = running
    return advantages, advantages + values


def ppo_loss(new_logprob, old_logprob, advantages, new_values, returns, entropy, clip, vf_coef, ent_coef):
    """CleanRL's clipped surrogate (no advantage normalisation, as the reference), plain MSE value loss."""
    log_ratio = new_logprob - old_logprob
    ratio = log_ratio.exp()
    policy_loss = torch.max(-advantages * ratio, -advantages * ratio.clamp(1 - clip, 1 + clip)).mean()
    value_loss = 0.5 * ((new_values - returns) ** 2).mean()
    entropy_loss = entropy.mean()
    with torch.no_grad():
        approx_kl = ((ratio - 1) - log_ratio).mean()
        clipfrac = ((ratio - 1).abs() > clip).float().mean()
    total = policy_loss - ent_coef * entropy_loss + vf_coef * value_loss
    return {"total": total, "policy": policy_loss, "value": value_loss, "entropy": entropy_loss,
            "approx_kl": approx_kl, "clipfrac": clipfrac}


class RunningStd:
    """Running variance of the discounted return per environment (the paper's reward scaling):
    rewards are divided by sqrt(var + 1e-8), var merged over every acting environment's return
    (Chan et al.'s parallel update of mean and variance)."""

    def __init__(self, n_envs: int, gamma: float):
        self.gamma, self.returns = gamma, np.zeros(n_envs)
        self.count, self.mean, self.var = 1e-4, 0.0, 1.0

    def scale(self, rewards: np.ndarray, acting: np.ndarray, ended: np.ndarray) -> np.ndarray:
        self.returns = np.where(acting, self.returns * self.gamma + rewards, self.returns)
        x = self.returns[acting]
        if len(x):
            n, mean, var = len(x), x.mean(), x.var()
            delta, total = mean - self.mean, self.count + n
            self.mean += delta * n / total
            self.var = (self.var * self.count + var * n + delta ** 2 * self.count * n / total) / total
            self.count = total
        self.returns[ended] = 0.0
        return rewards / math.sqrt(self.var + 1e-8)

    def state(self) -> dict:
        return {"returns": torch.tensor(self.returns), "count": float(self.count), "mean": float(self.mean),
                "var": float(self.var)}

    def load(self, state: dict) -> None:
        self.returns = state["returns"].numpy().copy()
        self.count, self.mean, self.var = state["count"], state["mean"], state["var"]
