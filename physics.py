"""physics.py -- the physics module of O2P2, Section 2.2 (sizes from the appendix).

    python physics.py       # checks permutation equivariance at paper size and prints the sizes

    o_bar_k = f_trans(o_k) + sum_{j != k} f_interact(o_k, o_j) + o_k            (Sec. 2.2)
    O_bar   = f_physics(O)

A unary transition f_trans applied to each object and a binary interaction f_interact applied to
every ordered pair, both MLPs with two hidden layers (512 at paper size, ReLU).  It makes one
prediction of the *steady state* after simulating physics indefinitely, not a rollout.

Batched over scenes with a variable number of objects: O is padded to N objects and ``valid``
(B, N) says which are real.  Padded objects take part in no sum (the MLPs read them as 0 and the
pairs are picked with torch.where, so even inf or NaN there stays out of the output and of the
gradients: a 0/1 mask would make inf * 0 = nan) and are returned unchanged, so whatever a padded
slot holds changes nothing.  The sum over j makes f_physics permutation-equivariant.

Letters: B scenes, N objects per scene (padded), D object size, Hd hidden size.
"""
from __future__ import annotations

import torch
from torch import nn


def mlp(d_in: int, hidden: int, d_out: int) -> nn.Sequential:
    """Two hidden layers, as the appendix says."""
    return nn.Sequential(nn.Linear(d_in, hidden), nn.ReLU(inplace=True), nn.Linear(hidden, hidden),
                         nn.ReLU(inplace=True), nn.Linear(hidden, d_out))


class Physics(nn.Module):
    """f_physics: O (B, N, D), valid (B, N) -> O_bar (B, N, D).

    >>> torch.manual_seed(0); f = Physics(D=8, hidden=16)  # doctest: +ELLIPSIS
    <...>
    >>> O = torch.randn(2, 4, 8); valid = torch.tensor([[1, 1, 1, 0], [1, 1, 0, 0]]).bool()
    >>> O_bar = f(O, valid); tuple(O_bar.shape)
    (2, 4, 8)

    Permuting the objects permutes the prediction (equivariance):

    >>> p = torch.tensor([2, 0, 1, 3])
    >>> torch.allclose(f(O[:, p], valid[:, p]), O_bar[:, p], atol=1e-6)
    True

    A padded object changes nothing, and is itself left as it was:

    >>> O2 = O.clone(); O2[0, 3] = float("inf")
    >>> torch.equal(f(O2, valid)[0, :3], O_bar[0, :3]), torch.equal(f(O2, valid)[0, 3], O2[0, 3])
    (True, True)

    and the parameters' gradients stay finite, inf in a padded slot or not:

    >>> f(O2, valid)[valid].sum().backward()
    >>> all(bool(p.grad.isfinite().all()) for p in f.parameters())
    True
    """

    def __init__(self, D: int = 256, hidden: int = 512):
        super().__init__()
        self.f_trans = mlp(D, hidden, D)
        self.f_interact = mlp(2 * D, hidden, D)

    def forward(self, O: torch.Tensor, valid: torch.Tensor | None = None) -> torch.Tensor:
        B, N, D = O.shape
        if valid is None:
            valid = torch.ones(B, N, dtype=torch.bool, device=O.device)
        O_in = torch.where(valid.unsqueeze(-1), O, 0.0)  # padded slots read as 0: inf there reaches no MLP, nor its gradients
        o_k = O_in.unsqueeze(2).expand(B, N, N, D)  # (B, N, N, D): row k
        o_j = O_in.unsqueeze(1).expand(B, N, N, D)  # (B, N, N, D): column j
        pair = self.f_interact(torch.cat([o_k, o_j], -1))  # (B, N, N, D) = f_interact(o_k, o_j)
        not_self = ~torch.eye(N, dtype=torch.bool, device=O.device)  # j != k
        w = (valid.unsqueeze(2) & valid.unsqueeze(1) & not_self).unsqueeze(-1)  # (B, N, N, 1)
        O_bar = self.f_trans(O_in) + torch.where(w, pair, 0.0).sum(2) + O_in  # o_bar_k = f_trans(o_k) + sum_{j!=k} f_interact(o_k, o_j) + o_k
        return torch.where(valid.unsqueeze(-1), O_bar, O)  # padded objects pass through untouched

    def first(self, O: torch.Tensor) -> torch.Tensor:
        """o_bar_0 alone (all objects valid): what planning needs for the block it just placed,
        at 1/N of the cost of f_interact over all pairs.  O (B, N, D) -> (B, D).

        >>> f = Physics(D=8, hidden=16); O = torch.randn(3, 4, 8)
        >>> torch.allclose(f.first(O), f(O)[:, 0], atol=1e-6)
        True
        """
        o_0 = O[:, 0]  # (B, D)
        pair = torch.cat([o_0.unsqueeze(1).expand_as(O[:, 1:]), O[:, 1:]], -1)  # (B, N-1, 2D): (o_0, o_j), j != 0
        return self.f_trans(o_0) + self.f_interact(pair).sum(1) + o_0  # f_trans(o_0) + sum_j f_interact(o_0, o_j) + o_0


if __name__ == "__main__":
    f = Physics()
    O, p = torch.randn(3, 5, 256), torch.randperm(5)
    ok = torch.allclose(f(O[:, p]), f(O)[:, p], atol=1e-5)
    print(f"f_trans {sum(q.numel() for q in f.f_trans.parameters()):,} params, "
          f"f_interact {sum(q.numel() for q in f.f_interact.parameters()):,} params, equivariant {ok}")
