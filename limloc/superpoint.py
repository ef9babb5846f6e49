"""SuperPoint (DeTone et al. 2018) in PyTorch, for weight files the user supplies.

No SuperPoint weights ship with the learned extra and nothing is downloaded: the network is built
here with the parameter names of the published checkpoint (``superpoint_v1.pth``: ``conv1a`` ...
``conv4b``, detector head ``convPa``/``convPb``, descriptor head ``convDa``/``convDb``) and loaded
from the file given as ``FeatureConfig.superpoint_weights``. Imported only by :mod:`limloc.learned`
once torch is known to be present.

Shapes and conventions:
- Input (B, 1, H, W) float in [0, 1]. The encoder downsamples by 8 (three 2x2 max-pools); images
  whose sides are not multiples of 8 are zero-padded on the bottom/right and the score map cropped
  back, so every pixel of the input can hold a keypoint.
- The detector head gives 65 logits per 8x8 cell: softmax, the 65th ("no keypoint") dropped, then
  channel ``c = 8 dy + dx`` is the score of pixel ``(8 i + dy, 8 j + dx)`` of cell ``(i, j)``.
- Keypoints are score-map indices ``(x, y)``: pixel centres at integer coordinates, our convention.
- Descriptors are sampled bilinearly from the coarse (H/8, W/8) map, whose cell ``j`` is centred at
  pixel ``8 j + 3.5``: coarse coordinate ``u = (x - 3.5) / 8`` (clamped at the border), then
  L2-normalised (256-D unit rows).
"""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F

CELL = 8
DESCRIPTOR_DIM = 256
# Parameter names of the published checkpoint, in the order of the layers (for error messages).
LAYERS = ("conv1a", "conv1b", "conv2a", "conv2b", "conv3a", "conv3b", "conv4a", "conv4b",
          "convPa", "convPb", "convDa", "convDb")


class SuperPointNet(nn.Module):
    """The SuperPoint encoder and its two heads; ``forward`` returns the raw head outputs.

    forward(x (B,1,H,W), H and W multiples of 8) -> (logits (B,65,H/8,W/8), descriptors (B,256,H/8,W/8)).
    """

    def __init__(self):
        super().__init__()
        widths = [(1, 64), (64, 64), (64, 64), (64, 64), (64, 128), (128, 128), (128, 128), (128, 128)]
        for name, (cin, cout) in zip(LAYERS[:8], widths):
            setattr(self, name, nn.Conv2d(cin, cout, 3, padding=1))
        self.convPa = nn.Conv2d(128, 256, 3, padding=1)
        self.convPb = nn.Conv2d(256, CELL * CELL + 1, 1)
        self.convDa = nn.Conv2d(128, 256, 3, padding=1)
        self.convDb = nn.Conv2d(256, DESCRIPTOR_DIM, 1)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        for k in range(4):
            x = F.relu(getattr(self, f"conv{k + 1}a")(x))
            x = F.relu(getattr(self, f"conv{k + 1}b")(x))
            if k < 3:
                x = F.max_pool2d(x, 2)
        logits = self.convPb(F.relu(self.convPa(x)))
        desc = self.convDb(F.relu(self.convDa(x)))
        return logits, desc


def cell_scores(logits: torch.Tensor) -> torch.Tensor:
    """(B, 65, h, w) detector logits -> (B, 8h, 8w) keypoint probabilities (dustbin dropped)."""
    b, _, h, w = logits.shape
    prob = F.softmax(logits, dim=1)[:, :-1]  # (B, 64, h, w), channel = 8 dy + dx
    return prob.reshape(b, CELL, CELL, h, w).permute(0, 3, 1, 4, 2).reshape(b, h * CELL, w * CELL)


def suppress(scores: torch.Tensor, radius: int) -> torch.Tensor:
    """Non-maximum suppression on (B, H, W) scores in (2r+1)^2 windows: non-maxima set to 0.

    Two extra rounds restore maxima that were only shadowed by already suppressed neighbours.
    """
    if radius <= 0:
        return scores

    def pool(t):
        return F.max_pool2d(t[:, None], 2 * radius + 1, stride=1, padding=radius)[:, 0]

    keep = scores == pool(scores)
    for _ in range(2):
        covered = pool(keep.float()) > 0
        rest = torch.where(covered, torch.zeros_like(scores), scores)
        keep = keep | ((rest == pool(rest)) & ~covered)
    return torch.where(keep, scores, torch.zeros_like(scores))


def sample_descriptors(coarse: torch.Tensor, keypoints: torch.Tensor) -> torch.Tensor:
    """Bilinear descriptors at keypoints.

    Args:
        coarse: (D, h, w) descriptor map, cell j centred at pixel 8 j + 3.5.
        keypoints: (N, 2) pixel (x, y), centres at integers.
    Returns:
        (N, D) unit rows.
    """
    d, h, w = coarse.shape
    if len(keypoints) == 0:
        return coarse.new_zeros((0, d))
    u = (keypoints - (CELL - 1) / 2) / CELL  # coarse coordinates, cell centres at integers
    size = torch.tensor([max(w - 1, 1), max(h - 1, 1)], dtype=u.dtype)
    grid = (2 * u / size - 1)[None, None]  # (1, 1, N, 2), align_corners: -1 / +1 = first / last centre
    out = F.grid_sample(coarse[None], grid, mode="bilinear", padding_mode="border", align_corners=True)
    return F.normalize(out[0, :, 0].t(), dim=1)


def detect(net: SuperPointNet, gray: torch.Tensor, max_keypoints: int, threshold: float = 0.0005,
           nms_radius: int = 4, border: int = 4) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Keypoints, descriptors and scores of one image.

    Args:
        gray: (1, 1, H, W) float in [0, 1].
        threshold: minimum keypoint probability; border: pixels at the image edge never keep one.
    Returns:
        keypoints (N, 2) float32 (x, y), descriptors (N, 256) unit rows, scores (N,), strongest first,
        N <= max_keypoints.
    """
    _, _, h, w = gray.shape
    ph, pw = -h % CELL, -w % CELL
    x = F.pad(gray, (0, pw, 0, ph)) if ph or pw else gray
    logits, coarse = net(x)
    scores = suppress(cell_scores(logits)[:, :h, :w], nms_radius)[0]
    if border:
        inner = torch.zeros_like(scores, dtype=torch.bool)
        inner[border:h - border, border:w - border] = True
        scores = torch.where(inner, scores, torch.zeros_like(scores))
    ys, xs = torch.nonzero(scores > threshold, as_tuple=True)
    s = scores[ys, xs]
    # Strongest first; ties by raster order so that runs are reproducible.
    order = torch.argsort(-s, stable=True)[:max_keypoints]
    kp = torch.stack([xs[order], ys[order]], dim=1).to(torch.float32)
    desc = sample_descriptors(F.normalize(coarse[0], dim=0), kp)
    return kp, desc, s[order]
