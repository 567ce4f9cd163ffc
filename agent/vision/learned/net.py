"""The rotated-box network (training side, torch; the runtime uses its ONNX export).

A small fully convolutional encoder-decoder, CenterNet-style: stride 2-4-8-16 encoder of plain
3 × 3 convolutions (batch norm, ReLU; the last one dilated for a receptive field that spans a
140 mm rod), a top-down path back to stride 4 with lateral additions, and one head with C class
heatmaps (sigmoid) and six regression channels (see `agent.vision.learned.decode`). The input is
the rectified BGR image as uint8-valued floats (1, 3, H, W); each image is standardized per
channel inside the network (colour and brightness vary per scene, the network sees contrast).
"""

from __future__ import annotations

import torch
from torch import nn

from agent.vision.learned.decode import HEAD_CHANNELS

STRIDE = 4


def _conv(cin: int, cout: int, stride: int = 1, dilation: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, padding=dilation, dilation=dilation, bias=False),
                         nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class RotatedBoxNet(nn.Module):
    def __init__(self, n_classes: int, width: int = 32) -> None:
        super().__init__()
        w = width
        self.n_classes = n_classes
        self.s2 = _conv(3, w // 2, 2)
        self.s4 = nn.Sequential(_conv(w // 2, w, 2), _conv(w, w))
        self.s8 = nn.Sequential(_conv(w, 2 * w, 2), _conv(2 * w, 2 * w))
        self.s16 = nn.Sequential(_conv(2 * w, 3 * w, 2), _conv(3 * w, 3 * w, dilation=2))
        self.lat16 = nn.Conv2d(3 * w, 2 * w, 1)
        self.top8 = _conv(2 * w, 2 * w)
        self.lat8 = nn.Conv2d(2 * w, w, 1)
        self.top4 = _conv(w, w)
        self.head = nn.Sequential(_conv(w, w), nn.Conv2d(w, n_classes + HEAD_CHANNELS, 1))
        nn.init.constant_(self.head[1].bias[:n_classes], -2.19)  # prior 0.1 (focal loss)

    def raw(self, x: torch.Tensor) -> torch.Tensor:
        """The head before the sigmoid (the training loss works on logits)."""
        mean = x.mean(dim=(2, 3), keepdim=True)
        std = x.std(dim=(2, 3), keepdim=True) + 8.0
        x = (x - mean) / std
        f4 = self.s4(self.s2(x))
        f8 = self.s8(f4)
        f16 = self.s16(f8)
        t8 = self.top8(f8 + nn.functional.interpolate(self.lat16(f16), scale_factor=2.0, mode="nearest"))
        t4 = self.top4(f4 + nn.functional.interpolate(self.lat8(t8), scale_factor=2.0, mode="nearest"))
        return self.head(t4)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.raw(x)
        return torch.cat([torch.sigmoid(y[:, : self.n_classes]), y[:, self.n_classes:]], dim=1)


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


def count_macs(model: nn.Module, height: int, width: int, channels: int = 3) -> int:
    """Multiply-accumulates of one forward pass of one input (convolutions and linear layers; the
    rest is negligible)."""
    macs = 0

    def hook(mod: nn.Module, _inp, out):  # noqa: ANN001
        nonlocal macs
        if isinstance(mod, nn.Linear):
            macs += mod.in_features * mod.out_features
            return
        k = mod.kernel_size[0] * mod.kernel_size[1] * (mod.in_channels // mod.groups)
        macs += int(out.numel() // out.shape[0]) * k

    hs = [m.register_forward_hook(hook) for m in model.modules() if isinstance(m, nn.Conv2d | nn.Linear)]
    was = model.training
    model.eval()
    with torch.no_grad():
        model(torch.zeros(1, channels, height, width))
    model.train(was)
    for h in hs:
        h.remove()
    return macs
