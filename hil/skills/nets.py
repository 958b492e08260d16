"""The torch networks of the skill models (imported only when a model is built: importing
:mod:`hil.skills` does not import torch).

- :class:`CVAE`: the conditional VAE of :class:`hil.skills.vae.ReactiveSkill` over flattened
  standardised trajectories ``y (n, n_steps * dim)`` given standardised contexts ``c (n, n_ctx)``.
- :class:`GRUSeq`: one GRU layer and a linear head, a member of
  :class:`hil.skills.sequential.SequentialSkill`'s ensemble; :class:`StackedGRUs` trains the members
  side by side.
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


class StackedGRUs(nn.Module):
    """Several :class:`GRUSeq` members as one block-diagonal GRU, to train them side by side.

    Member ``m`` owns hidden units ``m * hidden ...`` of each gate, the matching input columns (its
    copy of the inputs) and its head's rows; every weight outside the members' blocks is zero and
    its gradient is masked to zero, so no member sees another and Adam (elementwise) moves each
    member exactly as if it were trained alone. Why: the members are tiny (a dozen sequences of a
    dozen steps), so a step costs the same few dozen kernel calls whatever the width; one stacked
    step replaces one per member (about half the time for three).
    """

    def __init__(self, members: list[GRUSeq]) -> None:
        super().__init__()
        g0 = members[0].gru
        self.n_members = len(members)
        self.n_in, self.hidden, self.n_out = g0.input_size, g0.hidden_size, members[0].head.out_features
        M, H, n_in, V = self.n_members, self.hidden, self.n_in, self.n_out
        self.gru = nn.GRU(n_in * M, H * M, batch_first=True)
        self.head = nn.Linear(H * M, V * M)
        with torch.no_grad():
            for p in self.parameters():
                p.zero_()
            for m, net in enumerate(members):
                for dst, src in self._blocks(m, net):
                    dst.copy_(src)
        # Masks of the members' blocks (1 inside): the stacked weight's gradient is kept to them.
        self.masks: dict[str, torch.Tensor] = {n: torch.zeros_like(p) for n, p in self.named_parameters()}
        for m, net in enumerate(members):
            for dst, _ in self._blocks(m, net, self.masks):
                dst.fill_(1.0)
        for name, p in self.named_parameters():
            if not bool(self.masks[name].all()):  # the weights (each bias entry is one member's)
                p.register_hook(lambda g, mask=self.masks[name]: g * mask)  # type: ignore[no-untyped-call]

    def _blocks(
        self, m: int, net: GRUSeq, into: dict[str, torch.Tensor] | None = None
    ) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """``(stacked block, member tensor)`` pairs of member ``m`` (``net``), as views: the stacked
        parameters' (or those of ``into``, tensors of the same names and shapes)."""
        H, n_in, V, M = self.hidden, self.n_in, self.n_out, self.n_members
        big = into if into is not None else dict(self.named_parameters())
        own = dict(net.named_parameters())
        pairs = []
        for gate in range(3):  # r, z, n: the gates stacked in PyTorch's GRU weights
            rows = slice((gate * M + m) * H, (gate * M + m + 1) * H)
            mine = slice(gate * H, (gate + 1) * H)
            pairs += [
                (big["gru.weight_ih_l0"][rows, m * n_in : (m + 1) * n_in], own["gru.weight_ih_l0"][mine]),
                (big["gru.weight_hh_l0"][rows, m * H : (m + 1) * H], own["gru.weight_hh_l0"][mine]),
                (big["gru.bias_ih_l0"][rows], own["gru.bias_ih_l0"][mine]),
                (big["gru.bias_hh_l0"][rows], own["gru.bias_hh_l0"][mine]),
            ]
        pairs += [
            (big["head.weight"][m * V : (m + 1) * V, m * H : (m + 1) * H], own["head.weight"]),
            (big["head.bias"][m * V : (m + 1) * V], own["head.bias"]),
        ]
        return pairs

    def forward(self, xs: list[torch.Tensor]) -> list[torch.Tensor]:
        """Each member's logits ``(batch, steps, vocab)`` from its inputs ``(batch, steps, n_in)``."""
        h, _ = self.gru(torch.cat(xs, dim=-1))
        logits = self.head(h)
        V = self.n_out
        return [logits[..., m * V : (m + 1) * V] for m in range(self.n_members)]

    def unstack(self, members: list[GRUSeq]) -> None:
        """Copy each member's blocks back into ``members`` (the nets it was built from)."""
        with torch.no_grad():
            for m, net in enumerate(members):
                for src, dst in self._blocks(m, net):
                    dst.copy_(src)
