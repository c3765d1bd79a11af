"""Flow matching as pi0 and SmolVLA use it: stateless primitives shared by training and sampling.

Convention (pi0 / SmolVLA; t = 1 is NOISE, t = 0 is DATA):

    t   ~ Beta(1.5, 1) * 0.999 + 0.001          time, skewed toward the noisy end
    x_t = t * noise + (1 - t) * actions          straight path from data (t=0) to noise (t=1)
    u   = d x_t / d t = noise - actions          the velocity the network regresses
    L   = mean over valid entries of (v_theta(x_t, t) - u)^2
    sampling: x_1 = noise, x_{t+dt} = x_t + dt * v_theta(x_t, t), dt = -1/N, N Euler steps to t = 0

Beware: facebookresearch/flow_matching and most image papers use the opposite direction (t = 0 is
noise, velocity = data - noise). Mixing the two conventions flips the sign of the target.
"""

import torch


def sample_time(batch_size: int, device=None, generator: torch.Generator | None = None) -> torch.Tensor:
    """t ~ Beta(1.5, 1) * 0.999 + 0.001, one per sample: (B,). Never exactly 0, where x_t is the data."""
    # Beta(a, 1) has the closed-form inverse CDF u^(1/a), so no torch.distributions object (and its
    # global RNG) is needed and a generator makes the draw reproducible.
    u = torch.rand(batch_size, device=device, generator=generator)  # (B,)
    return u.pow(1.0 / 1.5) * 0.999 + 0.001


def interpolate(actions: torch.Tensor, noise: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """x_t = t * noise + (1 - t) * actions, t broadcast over (H, D): returns (B, H, D)."""
    t = t[:, None, None]  # (B, 1, 1)
    return t * noise + (1.0 - t) * actions


def velocity_target(actions: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
    """u = noise - actions: the constant velocity of the straight path, (B, H, D)."""
    return noise - actions


def masked_mse(pred: torch.Tensor, target: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Mean of (pred - target)^2 over the valid entries only.

    pred, target: (B, H, D); valid: bool, broadcastable to (B, H, D), e.g. (B, H, 1) for unpadded
    time steps. Padded steps past an episode's end and zero-padded action dims do not dilute the loss.
    """
    valid = valid.expand_as(pred).to(pred.dtype)  # (B, H, D)
    sq = (pred - target).pow(2) * valid  # (B, H, D)
    return sq.sum() / valid.sum().clamp(min=1.0)


def euler_sample(velocity_fn, noise: torch.Tensor, num_steps: int) -> torch.Tensor:
    """Integrate dx/dt = v(x, t) from t = 1 (noise) to t = 0 (actions) with num_steps Euler steps.

    velocity_fn(x_t (B, H, D), t (B,)) -> v (B, H, D). The prefix K/V cache lives inside velocity_fn,
    so each step costs only the action-expert (suffix) pass.
    """
    if isinstance(num_steps, bool) or not isinstance(num_steps, int) or num_steps < 1:
        raise ValueError(
            f"num_steps={num_steps!r}: the Euler sampler needs an integer >= 1 (None = the policy's)"
        )
    dt = -1.0 / num_steps
    x = noise
    t = torch.ones((x.shape[0],), device=x.device, dtype=torch.float32)  # (B,)
    for _ in range(num_steps):
        x = x + dt * velocity_fn(x, t)  # (B, H, D)
        # t accumulates in fp32 (0.9, 0.79999995, ...), as in the reference implementations: the time
        # embedding's shortest period is 4e-3, so even this 1e-7 drift moves the velocity by ~1e-4.
        t = t + dt
    return x
