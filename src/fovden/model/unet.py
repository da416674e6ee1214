"""A small UNet, one per scale (Milef & Kalantari 2021, Sec. 2; widths are ours, see NetworkConfig).

Only local operations (3x3 convolutions with zero padding, 2x2 max pooling, nearest 2x
upsampling), so a crop with enough context (``receptive_radius``) and an offset that is a
multiple of ``alignment`` gives exactly the crop of the full-frame result.
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F


def _conv_block(c_in: int, c_out: int, n_convs: int) -> nn.Sequential:
    layers: list[nn.Module] = []
    for k in range(n_convs):
        layers += [nn.Conv2d(c_in if k == 0 else c_out, c_out, 3, padding=1), nn.ReLU(inplace=True)]
    return nn.Sequential(*layers)


class UNet(nn.Module):
    """Encoder-decoder with skip connections.

    Args:
        in_channels: input width (see :mod:`fovden.model.channels`).
        out_channels: output width.
        widths: channels per level, finest first; ``len(widths) - 1`` poolings.
        convs_per_level: 3x3 convolutions per level in encoder and decoder.

    Input (N, in_channels, h, w) with h, w multiples of :attr:`alignment`;
    output (N, out_channels, h, w).
    """

    def __init__(self, in_channels: int, out_channels: int, widths: tuple[int, ...], convs_per_level: int):
        super().__init__()
        self.levels = len(widths)
        self.convs_per_level = convs_per_level
        self.enc = nn.ModuleList()
        c_prev = in_channels
        for w in widths:
            self.enc.append(_conv_block(c_prev, w, convs_per_level))
            c_prev = w
        self.dec = nn.ModuleList()
        for lvl in range(self.levels - 2, -1, -1):  # coarse to fine
            self.dec.append(_conv_block(widths[lvl + 1] + widths[lvl], widths[lvl], convs_per_level))
        self.head = nn.Conv2d(widths[0], out_channels, 1)

    @property
    def alignment(self) -> int:
        """Input sizes (and crop offsets) must be multiples of this: 2^(levels-1)."""
        return 2 ** (self.levels - 1)

    @property
    def receptive_radius(self) -> int:
        """Conservative receptive-field radius in input pixels.

        Encoder level l (stride 2^l) adds convs_per_level * 2^l, each pooling 2^l, each
        nearest upsampling into level l another 2^l and the decoder convs convs_per_level * 2^l.
        """
        k, L = self.convs_per_level, self.levels
        enc = sum(k * 2**lvl for lvl in range(L))
        dec = sum((2 + k) * 2**lvl for lvl in range(L - 1))  # pool + upsample + convs
        return enc + dec

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        skips = []
        for lvl, block in enumerate(self.enc):
            if lvl > 0:
                x = F.max_pool2d(x, 2)                      # (N, C, h/2^lvl, w/2^lvl)
            x = block(x)
            skips.append(x)
        for j, block in enumerate(self.dec):
            skip = skips[self.levels - 2 - j]
            x = F.interpolate(x, scale_factor=2.0, mode="nearest")  # back to the skip's size
            x = block(torch.cat((x, skip), dim=1))
        return self.head(x)                                  # (N, out_channels, h, w)
