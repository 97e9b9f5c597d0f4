"""The built-in VLA's network: a miniature pi0.5 with a flow-matching action-chunk head.

Observation -> conditioning vector:
  - agent and wrist images (B, S, S, 3) uint8 -> small CNNs (with coordinate channels, because
    where an object is decides the action), whose middle layers are FiLM-modulated by the prompt
    so that language can change *what the encoder looks at*, not only how features are mixed;
  - proprioceptive state (B, D), normalised with training-set statistics;
  - the prompt as a frozen MiniLM embedding (B, 384), projected by a learned layer.
A fusion MLP turns these into ``cond`` (B, W).

Action head (flow matching, as in pi0/pi0.5): a velocity field v(x_t, t, cond) over the flattened
(H, A) chunk. Training regresses v onto (actions - noise) at x_t = (1 - t) noise + t actions;
sampling integrates dx/dt = v from Gaussian noise at t=0 to t=1 with a few Euler steps.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn
from torch.nn import functional as F

from vlasteer.errors import ConfigError


@dataclass(frozen=True)
class ModelConfig:
    """Shape and capacity of the built-in VLA network."""

    image_size: int = 64
    """Side S of the square agent/wrist images the network takes."""
    state_dim: int = 4
    """D: width of the proprioceptive state vector."""
    action_horizon: int = 10
    """H: actions in one sampled chunk."""
    action_dim: int = 3
    """A: dimensions of one action ([vx, vy, grip] on the tabletop)."""
    replan_steps: int = 5
    """h: actions the rollout engine executes before asking again (metadata, not used by the net)."""
    text_dim: int = 384
    """Width of the frozen sentence embedding (all-MiniLM-L6-v2: 384)."""
    channels: tuple[int, ...] = (16, 32, 48, 64)
    """Conv channels per stride-2 stage of each image encoder."""
    image_feat: int = 128
    """Width of each image encoder's output."""
    width: int = 256
    """Width of the fusion MLP and of the conditioning vector."""
    head_width: int = 256
    """Width of the velocity-field MLP."""
    head_layers: int = 3
    """Residual blocks in the velocity-field MLP."""
    flow_steps: int = 10
    """Euler steps when sampling a chunk."""

    def __post_init__(self) -> None:
        stages = len(self.channels)
        if stages < 1 or self.image_size % (2**stages) != 0:
            raise ConfigError(
                f"image_size ({self.image_size}) must be divisible by 2**len(channels) ({2**stages}); "
                "change image_size or the number of conv stages"
            )
        for name in (
            "state_dim",
            "action_horizon",
            "action_dim",
            "text_dim",
            "width",
            "head_width",
            "flow_steps",
        ):
            if getattr(self, name) < 1:
                raise ConfigError(f"{name} must be positive, got {getattr(self, name)}")
        if not 1 <= self.replan_steps <= self.action_horizon:
            raise ConfigError(
                f"replan_steps ({self.replan_steps}) must be between 1 and action_horizon ({self.action_horizon})"
            )


class ImageEncoder(nn.Module):
    """(B, S, S, 3) uint8 (or float in [0, 255]) -> (B, F) features, FiLM-conditioned on the text after stage 1."""

    def __init__(self, cfg: ModelConfig, film_dim: int) -> None:
        super().__init__()
        chans = (5, *cfg.channels)  # RGB + (x, y) coordinate channels
        self.convs = nn.ModuleList(
            nn.Conv2d(chans[i], chans[i + 1], kernel_size=3, stride=2, padding=1)
            for i in range(len(cfg.channels))
        )
        self.norms = nn.ModuleList(nn.GroupNorm(min(8, c), c) for c in cfg.channels)
        # gamma/beta for stages 1.. (stage 0 sees raw pixels; modulating it buys little)
        self.films = nn.ModuleList(nn.Linear(film_dim, 2 * c) for c in cfg.channels[1:])
        for film in self.films:  # start as identity modulation
            nn.init.zeros_(film.weight)
            nn.init.zeros_(film.bias)
        side = cfg.image_size // (2 ** len(cfg.channels))
        self.out = nn.Linear(cfg.channels[-1] * side * side, cfg.image_feat)
        coords = torch.linspace(-1.0, 1.0, cfg.image_size)
        yy, xx = torch.meshgrid(coords, coords, indexing="ij")
        self.register_buffer("coords", torch.stack([xx, yy])[None], persistent=False)

    def forward(self, images: torch.Tensor, film: torch.Tensor) -> torch.Tensor:
        x = images.permute(0, 3, 1, 2).float() * (1.0 / 255.0) - 0.5
        x = torch.cat([x, self.coords.expand(x.shape[0], -1, -1, -1)], dim=1)
        for i, (conv, norm) in enumerate(zip(self.convs, self.norms, strict=True)):
            x = norm(conv(x))
            if i > 0:
                gamma, beta = self.films[i - 1](film).chunk(2, dim=-1)
                x = x * (1.0 + gamma[:, :, None, None]) + beta[:, :, None, None]
            x = F.gelu(x)
        return F.gelu(self.out(x.flatten(1)))


def time_embedding(t: torch.Tensor, dim: int = 64) -> torch.Tensor:
    """Sinusoidal embedding of flow time t (B,) in [0, 1] -> (B, dim)."""
    half = dim // 2
    freqs = torch.exp(torch.arange(half, dtype=torch.float32, device=t.device) * (-math.log(1000.0) / half))
    angles = t[:, None] * 1000.0 * freqs[None] / 10.0
    return torch.cat([angles.sin(), angles.cos()], dim=-1)


class ResidualBlock(nn.Module):
    def __init__(self, width: int, cond_width: int) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(width)
        self.film = nn.Linear(cond_width, 2 * width)
        self.fc1 = nn.Linear(width, width)
        self.fc2 = nn.Linear(width, width)
        nn.init.zeros_(self.fc2.weight)
        nn.init.zeros_(self.fc2.bias)

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        gamma, beta = self.film(cond).chunk(2, dim=-1)
        h = self.norm(x) * (1.0 + gamma) + beta
        return x + self.fc2(F.gelu(self.fc1(F.gelu(h))))


class VelocityField(nn.Module):
    """v(x_t (B, H*A), t (B,), cond (B, W)) -> (B, H*A)."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        chunk = cfg.action_horizon * cfg.action_dim
        self.inp = nn.Linear(chunk + 64, cfg.head_width)
        self.cond = nn.Linear(cfg.width + 64, cfg.head_width)
        self.blocks = nn.ModuleList(
            ResidualBlock(cfg.head_width, cfg.head_width) for _ in range(cfg.head_layers)
        )
        self.norm = nn.LayerNorm(cfg.head_width)
        self.out = nn.Linear(cfg.head_width, chunk)

    def forward(self, x_t: torch.Tensor, t: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        temb = time_embedding(t)
        h = self.inp(torch.cat([x_t, temb], dim=-1))
        c = F.gelu(self.cond(torch.cat([cond, temb], dim=-1)))
        for block in self.blocks:
            h = block(h, c)
        return self.out(F.gelu(self.norm(h)))


class VLANet(nn.Module):
    """Images + state + prompt embedding -> conditioning; flow-matching head -> action chunks (B, H, A)."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.text = nn.Sequential(
            nn.Linear(cfg.text_dim, cfg.width), nn.GELU(), nn.Linear(cfg.width, cfg.width)
        )
        self.agent = ImageEncoder(cfg, cfg.width)
        self.wrist = ImageEncoder(cfg, cfg.width)
        self.state = nn.Sequential(nn.Linear(cfg.state_dim, 64), nn.GELU())
        self.fuse = nn.Sequential(
            nn.Linear(2 * cfg.image_feat + 64 + cfg.width, cfg.width),
            nn.GELU(),
            nn.Linear(cfg.width, cfg.width),
            nn.GELU(),
        )
        self.head = VelocityField(cfg)
        # training-set statistics of the state, filled in by the trainer and saved with the weights
        self.register_buffer("state_mean", torch.zeros(cfg.state_dim))
        self.register_buffer("state_std", torch.ones(cfg.state_dim))

    def encode(
        self, agent_image: torch.Tensor, wrist_image: torch.Tensor, state: torch.Tensor, text: torch.Tensor
    ) -> torch.Tensor:
        """(B,S,S,3) uint8 x2, (B,D) float, (B,384) float -> cond (B, W)."""
        t = self.text(text)
        s = self.state((state - self.state_mean) / self.state_std)
        feats = [self.agent(agent_image, t), self.wrist(wrist_image, t), s, t]
        return self.fuse(torch.cat(feats, dim=-1))

    def flow_loss(
        self, cond: torch.Tensor, actions: torch.Tensor, generator: torch.Generator
    ) -> torch.Tensor:
        """Flow-matching loss for target chunks ``actions`` (B, H, A) given ``cond`` (B, W)."""
        x1 = actions.flatten(1)
        x0 = torch.randn(x1.shape, generator=generator)
        # pi0 draws flow time from Beta(1.5, 1) towards the noisy end; inverse CDF of u**1.5 keeps it seeded
        u = torch.rand(x1.shape[0], generator=generator)
        t = (1.0 - u.pow(1.0 / 1.5)).clamp(0.001, 0.999)
        x_t = (1.0 - t[:, None]) * x0 + t[:, None] * x1
        v = self.head(x_t, t, cond)
        return F.mse_loss(v, x1 - x0)

    @torch.no_grad()
    def sample(self, cond: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        """Integrate the velocity field from ``noise`` (B, H*A) at t=0 to t=1 -> chunks (B, H, A)."""
        steps = self.cfg.flow_steps
        x = noise
        dt = 1.0 / steps
        for k in range(steps):
            t = torch.full((x.shape[0],), k * dt, dtype=x.dtype)
            x = x + dt * self.head(x, t, cond)
        return x.view(-1, self.cfg.action_horizon, self.cfg.action_dim)
