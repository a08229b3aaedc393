"""GG-CNN (Morrison et al. 2018), layer for layer as in dougsm/ggcnn ``models/ggcnn.py``."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

FILTER_SIZES = (32, 16, 8, 8, 16, 32)
KERNEL_SIZES = (9, 5, 3, 3, 5, 9)
STRIDES = (3, 2, 2, 2, 2, 3)


class GGCNN(nn.Module):
    """The fully convolutional GG-CNN; returns (quality, cos 2θ, sin 2θ, width) maps.

    Its output has the input's size only when each side is a multiple of 12.
    """

    def __init__(self, input_channels: int = 1):
        super().__init__()
        f, k, s = FILTER_SIZES, KERNEL_SIZES, STRIDES
        self.conv1 = nn.Conv2d(input_channels, f[0], k[0], stride=s[0], padding=3)
        self.conv2 = nn.Conv2d(f[0], f[1], k[1], stride=s[1], padding=2)
        self.conv3 = nn.Conv2d(f[1], f[2], k[2], stride=s[2], padding=1)
        self.convt1 = nn.ConvTranspose2d(f[2], f[3], k[3], stride=s[3], padding=1, output_padding=1)
        self.convt2 = nn.ConvTranspose2d(f[3], f[4], k[4], stride=s[4], padding=2, output_padding=1)
        self.convt3 = nn.ConvTranspose2d(f[4], f[5], k[5], stride=s[5], padding=3, output_padding=1)
        self.pos_output = nn.Conv2d(f[5], 1, kernel_size=2)
        self.cos_output = nn.Conv2d(f[5], 1, kernel_size=2)
        self.sin_output = nn.Conv2d(f[5], 1, kernel_size=2)
        self.width_output = nn.Conv2d(f[5], 1, kernel_size=2)
        for m in self.modules():
            if isinstance(m, (nn.Conv2d, nn.ConvTranspose2d)):
                nn.init.xavier_uniform_(m.weight, gain=1)

    def trunk(self, x: torch.Tensor) -> torch.Tensor:
        """Everything before the four output heads."""
        x = F.relu(self.conv1(x))
        x = F.relu(self.conv2(x))
        x = F.relu(self.conv3(x))
        x = F.relu(self.convt1(x))
        x = F.relu(self.convt2(x))
        return F.relu(self.convt3(x))

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        x = self.trunk(x)
        return self.pos_output(x), self.cos_output(x), self.sin_output(x), self.width_output(x)
