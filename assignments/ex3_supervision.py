"""Exercise 3 -- module-wise supervision (Sec. 2.4).            check: python -m assignments.check 3

O2P2 is trained on pairs (I0, I1): the segments S0 of I0 go in, and the model must reconstruct I0
and predict I1:

    O = f_percept(S0),   O_bar = f_physics(O),   I0_hat = f_render(O),   I1_hat = f_render(O_bar)
    L_percept = L(I0_hat, I0),   L_physics = L(I1_hat, I1),   L_render = L_percept + L_physics

"The perception module is supervised by the reconstruction of I0, the physics engine is supervised
by the reconstruction of I1, and the rendering engine is supervised by the reconstruction of both
images."  Read literally, each module's gradient is the gradient of its own loss only:

    f_percept  <- d L_percept  / d theta_percept
    f_physics  <- d L_physics  / d theta_physics
    f_render   <- d (L_percept + L_physics) / d theta_render

Training takes ONE backward pass of ``L_percept + L_physics`` (train.train_step) with one optimiser.
Write the forward pass so that this single backward gives each module exactly its own gradient.

``model`` is a ``train.O2P2``: call its modules yourself (not ``model(...)``):
    model.percept(S)          S (B, N, 3, 64, 64)    -> O (B, N, D)
    model.physics(O, valid)   O (B, N, D), valid     -> O_bar (B, N, D)
    model.render(O, valid)    O (B, N, D), valid     -> (I_hat (B, 3, 64, 64), A, H)

The checker compares your outputs with the modules' and inspects the gradient of every module
after one backward pass of L_percept + L_physics.
"""
from __future__ import annotations

import torch

import train


def forward(model: train.O2P2, S0: torch.Tensor, valid: torch.Tensor) -> dict:
    """S0 (B, N, 3, 64, 64), valid (B, N) -> dict(O (B, N, D), O_bar (B, N, D),
    I0_hat (B, 3, 64, 64), I1_hat (B, 3, 64, 64))."""
    # YOUR CODE HERE
    raise NotImplementedError
