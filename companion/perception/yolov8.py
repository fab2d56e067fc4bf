"""YOLOv8-seg (FastSAM-s = yolov8s-seg, FastSAM-x = yolov8x-seg) in our own torch code.

Module tree and parameter names follow the ultralytics layout exactly, so a checkpoint's
state_dict (``model.0.conv.weight`` ... ``model.22.proto.cv3.bn.*``) loads strictly:
``YoloV8Seg.model`` is the 23-layer Sequential-like ModuleList.

``forward(x)`` (x: (B, 3, H, W) RGB in [0, 1], H and W multiples of 32) returns a dict:
``pred`` (B, 4 + nc + 32, A): boxes as centre x, y, w, h in input pixels (DFL-decoded), class
scores (sigmoid), mask coefficients; ``protos`` (B, 32, H/4, W/4); ``f4``/``f8``/``f16``/``f32``
the feature maps of layers 2 / 15 / 18 / 21 (method.md section 1).
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F

SIZES = {"s": (0.33, 0.50, 1024), "x": (1.00, 1.25, 512)}  # depth, width, max channels
FEATURE_LAYERS = (2, 15, 18, 21)
REG_MAX = 16
N_MASKS = 32


class Conv(nn.Module):
    def __init__(self, c1: int, c2: int, k: int = 1, s: int = 1, g: int = 1):
        super().__init__()
        self.conv = nn.Conv2d(c1, c2, k, s, k // 2, groups=g, bias=False)
        self.bn = nn.BatchNorm2d(c2, eps=1e-3, momentum=0.03)

    def forward(self, x):
        return F.silu(self.bn(self.conv(x)))


class Bottleneck(nn.Module):
    def __init__(self, c1: int, c2: int, shortcut: bool = True):
        super().__init__()
        self.cv1 = Conv(c1, c2, 3)
        self.cv2 = Conv(c2, c2, 3)
        self.add = shortcut and c1 == c2

    def forward(self, x):
        y = self.cv2(self.cv1(x))
        return x + y if self.add else y


class C2f(nn.Module):
    def __init__(self, c1: int, c2: int, n: int = 1, shortcut: bool = False):
        super().__init__()
        self.c = int(c2 * 0.5)
        self.cv1 = Conv(c1, 2 * self.c, 1)
        self.cv2 = Conv((2 + n) * self.c, c2, 1)
        self.m = nn.ModuleList(Bottleneck(self.c, self.c, shortcut) for _ in range(n))

    def forward(self, x):
        y = list(self.cv1(x).split((self.c, self.c), 1))
        for m in self.m:
            y.append(m(y[-1]))
        return self.cv2(torch.cat(y, 1))


class SPPF(nn.Module):
    def __init__(self, c1: int, c2: int, k: int = 5):
        super().__init__()
        c_ = c1 // 2
        self.cv1 = Conv(c1, c_, 1)
        self.cv2 = Conv(c_ * 4, c2, 1)
        self.m = nn.MaxPool2d(k, 1, k // 2)

    def forward(self, x):
        y = [self.cv1(x)]
        for _ in range(3):
            y.append(self.m(y[-1]))
        return self.cv2(torch.cat(y, 1))


class DFL(nn.Module):
    """Distribution focal loss integral: expected value of a 16-bin distribution per box side."""

    def __init__(self, c1: int = REG_MAX):
        super().__init__()
        self.conv = nn.Conv2d(c1, 1, 1, bias=False).requires_grad_(False)
        self.conv.weight.data[:] = torch.arange(c1, dtype=torch.float32).view(1, c1, 1, 1)
        self.c1 = c1

    def forward(self, x):  # (B, 4*c1, A) -> (B, 4, A)
        b, _, a = x.shape
        return self.conv(x.view(b, 4, self.c1, a).transpose(2, 1).softmax(1)).view(b, 4, a)


class Proto(nn.Module):
    def __init__(self, c1: int, c_: int = 256, c2: int = N_MASKS):
        super().__init__()
        self.cv1 = Conv(c1, c_, 3)
        self.upsample = nn.ConvTranspose2d(c_, c_, 2, 2, 0, bias=True)
        self.cv2 = Conv(c_, c_, 3)
        self.cv3 = Conv(c_, c2)

    def forward(self, x):
        return self.cv3(self.cv2(self.upsample(self.cv1(x))))


class Segment(nn.Module):
    def __init__(self, nc: int, ch: tuple[int, int, int], npr: int, strides=(8, 16, 32)):
        super().__init__()
        self.nc, self.nl, self.no = nc, len(ch), nc + 4 * REG_MAX
        self.strides = strides
        c2, c3 = max(16, ch[0] // 4, REG_MAX * 4), max(ch[0], min(nc, 100))
        self.cv2 = nn.ModuleList(nn.Sequential(Conv(x, c2, 3), Conv(c2, c2, 3), nn.Conv2d(c2, 4 * REG_MAX, 1)) for x in ch)
        self.cv3 = nn.ModuleList(nn.Sequential(Conv(x, c3, 3), Conv(c3, c3, 3), nn.Conv2d(c3, nc, 1)) for x in ch)
        self.dfl = DFL(REG_MAX)
        self.proto = Proto(ch[0], npr, N_MASKS)
        c4 = max(ch[0] // 4, N_MASKS)
        self.cv4 = nn.ModuleList(nn.Sequential(Conv(x, c4, 3), Conv(c4, c4, 3), nn.Conv2d(c4, N_MASKS, 1)) for x in ch)

    def forward(self, xs: list[torch.Tensor]):
        p = self.proto(xs[0])
        b = xs[0].shape[0]
        mc = torch.cat([self.cv4[i](xs[i]).view(b, N_MASKS, -1) for i in range(self.nl)], 2)
        box, cls, anchors, stride_t = [], [], [], []
        for i in range(self.nl):
            box.append(self.cv2[i](xs[i]).view(b, 4 * REG_MAX, -1))
            cls.append(self.cv3[i](xs[i]).view(b, self.nc, -1))
            h, w = xs[i].shape[-2:]
            s = self.strides[i]
            sy, sx = torch.meshgrid(torch.arange(h, dtype=xs[i].dtype, device=xs[i].device) + 0.5,
                                    torch.arange(w, dtype=xs[i].dtype, device=xs[i].device) + 0.5, indexing="ij")
            anchors.append(torch.stack((sx, sy), 0).view(2, -1))
            stride_t.append(torch.full((1, h * w), float(s), dtype=xs[i].dtype, device=xs[i].device))
        anchors = torch.cat(anchors, 1)[None]
        stride_t = torch.cat(stride_t, 1)[None]
        d = self.dfl(torch.cat(box, 2))  # left, top, right, bottom distances in cells
        lt, rb = d[:, :2], d[:, 2:]
        x1y1, x2y2 = anchors - lt, anchors + rb
        boxes = torch.cat(((x1y1 + x2y2) / 2, x2y2 - x1y1), 1) * stride_t
        return torch.cat((boxes, torch.cat(cls, 2).sigmoid(), mc), 1), p


class YoloV8Seg(nn.Module):
    def __init__(self, size: str = "s", nc: int = 1):
        super().__init__()
        if size not in SIZES:
            raise ValueError(f"model size {size!r}: one of {sorted(SIZES)}")
        depth, width, maxc = SIZES[size]
        self.size, self.nc = size, nc

        def c(ch: int) -> int:
            return int(math.ceil(min(ch, maxc) * width / 8) * 8)

        def n(k: int) -> int:
            return max(round(k * depth), 1)

        c64, c128, c256, c512, c1024 = c(64), c(128), c(256), c(512), c(1024)
        layers = [
            Conv(3, c64, 3, 2), Conv(c64, c128, 3, 2), C2f(c128, c128, n(3), True),  # 0-2 (P2/4)
            Conv(c128, c256, 3, 2), C2f(c256, c256, n(6), True),  # 3-4 (P3/8)
            Conv(c256, c512, 3, 2), C2f(c512, c512, n(6), True),  # 5-6 (P4/16)
            Conv(c512, c1024, 3, 2), C2f(c1024, c1024, n(3), True), SPPF(c1024, c1024, 5),  # 7-9 (P5/32)
            nn.Upsample(scale_factor=2.0, mode="nearest"), nn.Identity(), C2f(c1024 + c512, c512, n(3)),  # 10-12
            nn.Upsample(scale_factor=2.0, mode="nearest"), nn.Identity(), C2f(c512 + c256, c256, n(3)),  # 13-15
            Conv(c256, c256, 3, 2), nn.Identity(), C2f(c256 + c512, c512, n(3)),  # 16-18
            Conv(c512, c512, 3, 2), nn.Identity(), C2f(c512 + c1024, c1024, n(3)),  # 19-21
            Segment(nc, (c256, c512, c1024), npr=c(256)),  # 22: proto width scales like the rest
        ]
        self.model = nn.ModuleList(layers)
        self.feature_channels = (c128, c256, c512, c1024)

    def forward(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        m = self.model
        y2 = m[2](m[1](m[0](x)))
        y4 = m[4](m[3](y2))
        y6 = m[6](m[5](y4))
        y9 = m[9](m[8](m[7](y6)))
        y12 = m[12](torch.cat([m[10](y9), y6], 1))
        y15 = m[15](torch.cat([m[13](y12), y4], 1))
        y18 = m[18](torch.cat([m[16](y15), y12], 1))
        y21 = m[21](torch.cat([m[19](y18), y9], 1))
        pred, protos = m[22]([y15, y18, y21])
        return {"pred": pred, "protos": protos, "f4": y2, "f8": y15, "f16": y18, "f32": y21}


OUTPUT_NAMES = ("pred", "protos", "f4", "f8", "f16", "f32")


def calibrate_batchnorm(net: YoloV8Seg, x: torch.Tensor) -> YoloV8Seg:
    """Set every BatchNorm's running statistics to those of ``x``'s activations (eval mode after).

    For random-weight networks in tests and exports: with the default statistics (mean 0, var 1)
    activations shrink by orders of magnitude per layer, which would make output comparisons
    meaningless; calibrated, every layer's output has about unit scale, as in a trained network.
    """
    bns = [m for m in net.modules() if isinstance(m, nn.BatchNorm2d)]
    saved = [m.momentum for m in bns]
    for m in bns:
        m.momentum = 1.0
    net.train()
    with torch.no_grad():
        net(x)
    for m, mom in zip(bns, saved):
        m.momentum = mom
    return net.eval()
