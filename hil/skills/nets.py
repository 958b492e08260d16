"""The torch networks of the skill models (imported only when a model is built: importing
:mod:`hil.skills` does not import torch).

- :class:`CVAE`: the conditional VAE of :class:`hil.skills.vae.ReactiveSkill` over flattened
  standardised trajectories ``y (n, n_steps * dim)`` given standardised contexts ``c (n, n_ctx)``.
- :class:`GRUSeq`: one GRU layer and a linear head, a member of
  :class:`hil.skills.sequential.SequentialSkill`'s ensemble.
"""

from __future__ import annotations

import torch
from torch import nn


class CVAE(nn.Module):
    """Encoder q(z | y, c), decoder p(y | z, c).

    ``centered``: the decoder outputs ``dec(z, c) - dec(0, c)``, so the prior mean decodes exactly to
    the linear context trend fitted outside the network (the conditional mean; why: with a dozen
    demos per primitive a nonlinear context path memorises instead of generalising, and a small KL
    weight alone does not pin the prior mean). Without centering a learned linear context path
    (``skip``) is added instead. ``ctx_in_mlp``: the decoder MLP sees the context too.
    """

    def __init__(
        self, flat: int, n_ctx: int, latent: int, hidden: int, ctx_in_mlp: bool = False, centered: bool = True
    ) -> None:
        super().__init__()
        self.enc = nn.Sequential(
            nn.Linear(flat + n_ctx, hidden),
            nn.ELU(),
            nn.Linear(hidden, hidden),
            nn.ELU(),
            nn.Linear(hidden, 2 * latent),
        )
        self.dec_ctx = n_ctx if ctx_in_mlp else 0
        self.dec = nn.Sequential(
            nn.Linear(latent + self.dec_ctx, hidden),
            nn.ELU(),
            nn.Linear(hidden, hidden),
            nn.ELU(),
            nn.Linear(hidden, flat),
        )
        self.skip = nn.Linear(n_ctx, flat) if n_ctx > 0 and not centered else None
        self.centered = centered
        self.latent = latent

    def encode(self, y: torch.Tensor, c: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Posterior mean and log-variance ``(n, latent)`` of standardised ``y`` given ``c``."""
        h = self.enc(torch.cat([y, c], dim=1))
        return h[:, : self.latent], h[:, self.latent :].clamp(-12.0, 6.0)

    def decode(self, z: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        """Standardised trajectories ``(n, n_steps * dim)`` from latents and context."""
        out: torch.Tensor = self.dec(torch.cat([z, c], dim=1) if self.dec_ctx else z)
        if self.centered:
            z0 = torch.zeros_like(z)
            out = out - self.dec(torch.cat([z0, c], dim=1) if self.dec_ctx else z0)
        if self.skip is not None:
            out = out + self.skip(c)
        return out


class GRUSeq(nn.Module):
    """One GRU layer and a linear head over the next-token vocabulary."""

    def __init__(self, n_in: int, hidden: int, n_out: int) -> None:
        super().__init__()
        self.gru = nn.GRU(n_in, hidden, batch_first=True)
        self.head = nn.Linear(hidden, n_out)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Logits ``(batch, steps, vocab)`` from inputs ``(batch, steps, n_in)``."""
        h, _ = self.gru(x)
        logits: torch.Tensor = self.head(h)
        return logits
