"""GG-CNN2 (Morrison et al. 2019), layer for layer as in dougsm/ggcnn ``models/ggcnn2.py``."""

from __future__ import annotations

import torch
from torch import nn


class GGCNN2(nn.Module):
    """GG-CNN2 with dilated convolutions; input sides must be multiples of 4."""

    def __init__(self, input_channels: int = 1, filter_sizes: tuple[int, ...] | None = None,
                 l3_k_size: int = 5, dilations: tuple[int, ...] | None = None):
        super().__init__()
        f = tuple(filter_sizes or (16, 16, 32, 16))
        d = tuple(dilations or (2, 4))
        self.features = nn.Sequential(
            nn.Conv2d(input_channels, f[0], kernel_size=11, stride=1, padding=5, bias=True),
            nn.ReLU(inplace=True),
            nn.Conv2d(f[0], f[0], kernel_size=5, stride=1, padding=2, bias=True),
            nn.ReLU(inplace=True),
            nn.MaxPool2d(kernel_size=2, stride=2),
            nn.Conv2d(f[0], f[1], kernel_size=5, stride=1, padding=2, bias=True),
            nn.ReLU(inplace=True),
            nn.Conv2d(f[1], f[1], kernel_size=5, stride=1, padding=2, bias=True),
            nn.ReLU(inplace=True),
            nn.MaxPool2d(kernel_size=2, stride=2),
            nn.Conv2d(f[1], f[2], kernel_size=l3_k_size, dilation=d[0], stride=1,
                      padding=(l3_k_size // 2 * d[0]), bias=True),
            nn.ReLU(inplace=True),
            nn.Conv2d(f[2], f[2], kernel_size=l3_k_size, dilation=d[1], stride=1,
                      padding=(l3_k_size // 2 * d[1]), bias=True),
            nn.ReLU(inplace=True),
            nn.UpsamplingBilinear2d(scale_factor=2),
            nn.Conv2d(f[2], f[3], 3, padding=1),
            nn.ReLU(inplace=True),
            nn.UpsamplingBilinear2d(scale_factor=2),
            nn.Conv2d(f[3], f[3], 3, padding=1),
            nn.ReLU(inplace=True),
        )
        self.pos_output = nn.Conv2d(f[3], 1, kernel_size=1)
        self.cos_output = nn.Conv2d(f[3], 1, kernel_size=1)
        self.sin_output = nn.Conv2d(f[3], 1, kernel_size=1)
        self.width_output = nn.Conv2d(f[3], 1, kernel_size=1)
        for m in self.modules():
            if isinstance(m, (nn.Conv2d, nn.ConvTranspose2d)):
                nn.init.xavier_uniform_(m.weight, gain=1)

    def trunk(self, x: torch.Tensor) -> torch.Tensor:
        """Everything before the four output heads."""
        return self.features(x)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        x = self.features(x)
        return self.pos_output(x), self.cos_output(x), self.sin_output(x), self.width_output(x)
