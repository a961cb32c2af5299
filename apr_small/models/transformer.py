"""A transformer encoder written out: sine positional encodings, multi-head self-attention, post-LN layers.

The course's first transformer (chapter 11, TransAPR), in plain PyTorch so that every
step can be read and its attention weights plotted (``nn.TransformerEncoderLayer`` hides
them):

* :func:`sine_encoding_1d` -- the fixed sine/cosine encoding of Vaswani et al. 2017, the
  temporal encoding of Eq. (5) of TransAPR (``omega_k = 1 / 10000^(2k/d)``);
* :func:`sine_encoding_2d` -- Eqs. (1)-(2) of TransAPR: ``d/2`` channels encode the row,
  ``d/2`` the column, each with ``omega_k = 1 / 10000^(2k/(d/2))``;
* :class:`MultiHeadSelfAttention` -- ``softmax(Q K^T / sqrt(d_k)) V`` per head, heads
  concatenated and projected (Vaswani et al. 2017, Sec. 3.2);
* :class:`EncoderLayer` -- Eqs. (3)-(4) of TransAPR, post-LN:
  ``P' = LN(MHA(P) + P)``, ``P_out = LN(MLP(P') + P')``; ``norm_first=True`` gives the
  pre-LN layer ``P' = P + MHA(LN(P))``, ``P_out = P' + MLP(LN(P'))`` for comparison;
* :class:`TransformerEncoder` -- L layers; returns every layer's output.

Tokens are batch-first ``(B, N, d)``. Every attention module keeps the weights of its last
forward pass, detached, in ``last_attention`` ``(B, heads, N, N)`` (row ``i`` = query
token ``i``; rows sum to 1) and returns them from ``forward(x, return_attention=True)``.

Choices where the papers leave room (ours, the usual ones): Q, K, V and the output
projection are ``d x d`` linear layers with biases; the MLP is ``Linear(d, ffn) -> ReLU ->
dropout -> Linear(ffn, d)``; dropout (rate ``dropout``) acts on the attention weights, on
the MLP's hidden layer and on each sub-layer's output before its residual sum, as in
``nn.TransformerEncoderLayer``; weights Xavier-uniform, biases 0. With ``dropout=0`` an
:class:`EncoderLayer` computes exactly what ``nn.TransformerEncoderLayer(d, heads, ffn,
batch_first=True)`` computes with the same weights (tested).

Parameters of one layer: ``4 (d^2 + d)`` (Q, K, V, output) ``+ (d ffn + ffn) + (ffn d + d)``
(MLP) ``+ 4 d`` (two LayerNorms) -- 3,152,384 for d = 512, ffn = 2048.
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F

from .blocks import _AttentionModule

__all__ = ["sine_encoding_1d", "sine_encoding_2d", "MultiHeadSelfAttention", "EncoderLayer",
           "TransformerEncoder", "encoder_layer_parameters"]


def _check_dim(d: int, multiple: int, what: str) -> None:
    if not isinstance(d, int) or d < multiple or d % multiple:
        raise ValueError(f"{what} needs d to be a positive multiple of {multiple}, got d={d!r}")


def sine_encoding_1d(positions, d: int, temperature: float = 10000.0) -> torch.Tensor:
    """Eq. (5) of TransAPR (Eq. (1) with ``omega_k = 1/10000^(2k/d)``): ``(N, d)``.

    ``PE[pos, 2k] = sin(pos omega_k)``, ``PE[pos, 2k+1] = cos(pos omega_k)``, ``k = 0 .. d/2 - 1``.
    ``positions``: an int ``N`` (positions ``0 .. N-1``) or a 1-D tensor of positions.
    """
    _check_dim(d, 2, "sine_encoding_1d")
    pos = torch.arange(positions) if isinstance(positions, int) else torch.as_tensor(positions)
    if pos.dim() != 1:
        raise ValueError(f"positions must be an int or a 1-D tensor, got shape {tuple(pos.shape)}")
    k = torch.arange(d // 2, dtype=torch.float32)
    omega = temperature ** (-2.0 * k / d)                       # (d/2,)
    angle = pos.to(torch.float32)[:, None] * omega              # (N, d/2)
    return torch.stack([angle.sin(), angle.cos()], dim=-1).flatten(1)   # interleaved sin, cos


def sine_encoding_2d(height: int, width: int, d: int, temperature: float = 10000.0) -> torch.Tensor:
    """Eqs. (1)-(2) of TransAPR: the fixed 2-D encoding ``E`` of an ``height x width`` map, ``(H W, d)``.

    Channels ``0 .. d/2 - 1`` are Eq. (1) of the row ``y`` and channels ``d/2 .. d - 1`` Eq. (1)
    of the column ``x``, each with ``d/2`` sines and cosines, ``omega_k = 1/10000^(2k/(d/2))``.
    Tokens are in row-major order (token ``y * width + x``), the order of ``flatten(2)`` of a
    ``(B, d, H, W)`` map. Positions count from 0. (The row-then-column order is DETR's
    ``PositionEmbeddingSine`` with ``normalize=False``; the paper does not say which comes first.)
    """
    _check_dim(d, 4, "sine_encoding_2d")
    if height < 1 or width < 1:
        raise ValueError(f"height and width must be >= 1, got {height}, {width}")
    e_y = sine_encoding_1d(height, d // 2, temperature)        # (H, d/2)
    e_x = sine_encoding_1d(width, d // 2, temperature)         # (W, d/2)
    grid = torch.cat([e_y[:, None, :].expand(height, width, d // 2),
                      e_x[None, :, :].expand(height, width, d // 2)], dim=-1)
    return grid.reshape(height * width, d)


class MultiHeadSelfAttention(_AttentionModule):
    """Multi-head self-attention (Vaswani et al. 2017): ``(B, N, d) -> (B, N, d)``.

    ``Q = X W_Q``, ``K = X W_K``, ``V = X W_V`` split into ``heads`` heads of ``d_k = d / heads``
    channels; per head ``A = softmax(Q K^T / sqrt(d_k))`` ``(B, heads, N, N)`` and ``A V``;
    heads concatenated and projected by ``W_O``. ``last_attention`` holds ``A``.
    """

    def __init__(self, d: int, heads: int, dropout: float = 0.0, keep_attention: bool = True):
        super().__init__(keep_attention)
        if heads < 1 or d % heads:
            raise ValueError(f"d={d} must be divisible by heads={heads}")
        self.d, self.heads, self.d_k = d, heads, d // heads
        self.q = nn.Linear(d, d)
        self.k = nn.Linear(d, d)
        self.v = nn.Linear(d, d)
        self.out = nn.Linear(d, d)
        self.dropout = nn.Dropout(dropout)
        for lin in (self.q, self.k, self.v, self.out):
            nn.init.xavier_uniform_(lin.weight)
            nn.init.zeros_(lin.bias)

    def _split(self, x: torch.Tensor) -> torch.Tensor:
        B, N, _ = x.shape
        return x.view(B, N, self.heads, self.d_k).transpose(1, 2)         # (B, heads, N, d_k)

    def forward(self, x: torch.Tensor, return_attention: bool = False):
        if x.dim() != 3 or x.shape[-1] != self.d:
            raise ValueError(f"MultiHeadSelfAttention expects (B, N, {self.d}) tokens, got {tuple(x.shape)}")
        q, k, v = self._split(self.q(x)), self._split(self.k(x)), self._split(self.v(x))
        attention = torch.softmax(q @ k.transpose(-1, -2) / math.sqrt(self.d_k), dim=-1)
        y = self.dropout(attention) @ v                                     # (B, heads, N, d_k)
        y = self.out(y.transpose(1, 2).reshape(x.shape))
        return self._finish(y, attention, return_attention)


class EncoderLayer(nn.Module):
    """One encoder layer, Eqs. (3)-(4) of TransAPR (post-LN): ``(B, N, d) -> (B, N, d)``.

    ``P' = LN(MHA(P) + P)``, ``P_out = LN(MLP(P') + P')``. ``norm_first=True``: the pre-LN
    layer ``P' = P + MHA(LN(P))``, ``P_out = P' + MLP(LN(P'))`` (not TransAPR's; for the
    chapter's comparison). The attention module is ``self.attention``.
    """

    def __init__(self, d: int, heads: int, ffn: int, dropout: float = 0.0, norm_first: bool = False,
                 keep_attention: bool = True):
        super().__init__()
        if ffn < 1:
            raise ValueError(f"ffn must be >= 1, got {ffn}")
        self.norm_first = norm_first
        self.attention = MultiHeadSelfAttention(d, heads, dropout, keep_attention)
        self.fc1 = nn.Linear(d, ffn)
        self.fc2 = nn.Linear(ffn, d)
        self.norm1 = nn.LayerNorm(d)
        self.norm2 = nn.LayerNorm(d)
        self.dropout = nn.Dropout(dropout)        # on the MLP's hidden layer
        self.dropout1 = nn.Dropout(dropout)       # on the attention output
        self.dropout2 = nn.Dropout(dropout)       # on the MLP output
        for lin in (self.fc1, self.fc2):
            nn.init.xavier_uniform_(lin.weight)
            nn.init.zeros_(lin.bias)

    def mlp(self, x: torch.Tensor) -> torch.Tensor:
        """The position-wise MLP ``Linear(d, ffn) -> ReLU -> dropout -> Linear(ffn, d)``."""
        return self.fc2(self.dropout(F.relu(self.fc1(x))))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.norm_first:
            x = x + self.dropout1(self.attention(self.norm1(x)))
            return x + self.dropout2(self.mlp(self.norm2(x)))
        x = self.norm1(self.dropout1(self.attention(x)) + x)                # Eq. (3)
        return self.norm2(self.dropout2(self.mlp(x)) + x)                   # Eq. (4)


class TransformerEncoder(nn.Module):
    """``layers`` :class:`EncoderLayer` s in a row: ``forward(x) -> [out_1, ..., out_L]``, each ``(B, N, d)``.

    With ``norm_first=True`` (pre-LN) a final LayerNorm is applied to every returned output
    (the residual stream of a pre-LN stack is not normalised; DETR's decoder does the same
    with its intermediate outputs). ``attention_maps()``: the last attention of every layer.
    """

    def __init__(self, d: int, layers: int, heads: int, ffn: int, dropout: float = 0.0,
                 norm_first: bool = False, keep_attention: bool = True):
        super().__init__()
        if layers < 1:
            raise ValueError(f"layers must be >= 1, got {layers}")
        self.d = d
        self.layers = nn.ModuleList(EncoderLayer(d, heads, ffn, dropout, norm_first, keep_attention)
                                    for _ in range(layers))
        self.norm = nn.LayerNorm(d) if norm_first else None

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        outs = []
        for layer in self.layers:
            x = layer(x)
            outs.append(x if self.norm is None else self.norm(x))
        return outs

    def attention_maps(self) -> list[torch.Tensor | None]:
        """``[(B, heads, N, N)]`` per layer, from the last forward pass (``None`` before one)."""
        return [layer.attention.last_attention for layer in self.layers]


def encoder_layer_parameters(d: int, ffn: int) -> int:
    """Parameters of one :class:`EncoderLayer`: ``4 (d^2 + d) + (d ffn + ffn) + (ffn d + d) + 4 d``."""
    return 4 * (d * d + d) + (d * ffn + ffn) + (ffn * d + d) + 4 * d
