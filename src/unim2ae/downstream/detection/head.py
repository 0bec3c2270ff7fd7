"""TransFusion head network (reference §4.1-§4.3, §4.7, §4.8): heatmap -> top-Q queries -> one decoder layer -> boxes.

Axis names: ``B`` batch, ``C`` channels, ``K`` classes, ``Q`` proposals, ``X, Y`` the head's BEV map (x-major
``[B, C, X, Y]``, flat cell ``ix * Y + iy``). Positions are in feature-cell units: cell ``(ix, iy)`` has centre
``(ix + 0.5, iy + 0.5)``. Targets, losses and the assigner live beside this file; this one is the network and
its test-time decoding.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from unim2ae.downstream.detection.classes import DETECTION_CLASSES, NUM_CLASSES
from unim2ae.downstream.detection.outputs import Detections, TransFusionOutput

# the regression heads in the box coder's code order (TransFusionOutput.box_code)
REGRESSION_HEADS: tuple[tuple[str, int], ...] = (("center", 2), ("height", 1), ("dim", 3), ("rot", 2), ("vel", 2))


@dataclass(frozen=True)
class TransFusionHeadConfig:
    """Defaults = the official head (§4.1).

    Attributes:
        unsuppressed_classes: classes whose heatmap skips the local-max filter (and its border ring).
        head_conv: hidden width of every prediction FFN.
        bn_momentum: momentum of every BatchNorm of the head (the official sets 0.1 on all of them).
        heatmap_init_bias: the initial bias of the last conv of the dense heatmap and of the query ``heatmap``
            prediction head (the focal-loss prior: -2.19 gives every cell a probability of 0.1); ``None`` keeps
            PyTorch's default bias, as the official code does (its ``FFN.init_bias`` -2.19 is configured but never
            applied, reference §4.8; fidelity D28).
    """

    hidden_channel: int = 128
    num_proposals: int = 200
    num_heads: int = 8
    ffn_channel: int = 256
    dropout: float = 0.1
    nms_kernel_size: int = 3
    unsuppressed_classes: tuple[str, ...] = ("pedestrian", "traffic_cone")
    head_conv: int = 64
    bn_momentum: float = 0.1
    heatmap_init_bias: float | None = None

    def __post_init__(self) -> None:
        unknown = [c for c in self.unsuppressed_classes if c not in DETECTION_CLASSES]
        checks = [
            (
                self.hidden_channel % self.num_heads == 0,
                f"hidden_channel {self.hidden_channel} not divisible by num_heads {self.num_heads}",
            ),
            (self.num_proposals >= 1, f"num_proposals {self.num_proposals} must be >= 1"),
            (self.nms_kernel_size % 2 == 1, f"nms_kernel_size {self.nms_kernel_size} must be odd"),
            (not unknown, f"unsuppressed_classes {unknown} are not detection classes"),
            (0.0 <= self.dropout < 1.0, f"dropout {self.dropout} must be in [0, 1)"),
        ]
        for ok, msg in checks:
            if not ok:
                raise ValueError(f"TransFusionHeadConfig: {msg}")

    @property
    def unsuppressed_class_ids(self) -> tuple[int, ...]:
        return tuple(DETECTION_CLASSES.index(c) for c in self.unsuppressed_classes)

    @classmethod
    def paper(cls) -> TransFusionHeadConfig:
        return cls()

    @classmethod
    def tiny(cls) -> TransFusionHeadConfig:
        return cls(hidden_channel=32, num_heads=2, ffn_channel=64, num_proposals=20, head_conv=16)


# ---- pure functions: positions, local maxima, proposals -------------------------------------------------
def bev_cell_centers(size_xy: tuple[int, int], device: torch.device | str | None = None) -> torch.Tensor:
    """``(X * Y, 2)`` fp32 cell centres ``(ix + 0.5, iy + 0.5)``, row ``ix * Y + iy`` (meshgrid 'ij')."""
    X, Y = size_xy
    gx, gy = torch.meshgrid(
        torch.arange(X, dtype=torch.float32, device=device),
        torch.arange(Y, dtype=torch.float32, device=device),
        indexing="ij",
    )
    return torch.stack([gx, gy], dim=-1).view(X * Y, 2) + 0.5


def local_max_filter(prob: torch.Tensor, kernel_size: int, unsuppressed_class_ids: tuple[int, ...]) -> torch.Tensor:
    """Keep only the local maxima of a heatmap (§4.3 step 4).

    ``prob [B, K, X, Y]`` -> ``[B, K, X, Y]``: a cell keeps its value where it equals the max of its
    ``kernel_size`` square window (ties all kept), else 0. As in the official code the windows are unpadded,
    so the outer ``kernel_size // 2`` ring is set to 0; classes in ``unsuppressed_class_ids`` are kept whole.
    """
    if prob.dim() != 4:
        raise ValueError(f"local_max_filter: prob must be [B, K, X, Y], got {tuple(prob.shape)}")
    pad = kernel_size // 2
    local_max = torch.zeros_like(prob)
    inner = F.max_pool2d(prob, kernel_size=kernel_size, stride=1, padding=0)
    local_max[:, :, pad : prob.shape[2] - pad, pad : prob.shape[3] - pad] = inner
    keep = list(unsuppressed_class_ids)
    local_max[:, keep] = prob[:, keep]
    return prob * (prob == local_max)


def top_proposals(prob: torch.Tensor, num: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The ``num`` highest scores over all classes and cells. ``prob [B, K, X, Y]`` ->
    ``labels (B, num)`` int64 class, ``cells (B, num)`` int64 flat cell ``ix * Y + iy``, best first."""
    B, K, X, Y = prob.shape
    if num > K * X * Y:
        raise ValueError(f"top_proposals: {num} proposals from only {K * X * Y} (class, cell) pairs")
    idx = prob.reshape(B, K * X * Y).topk(num, dim=1, sorted=True).indices
    return idx // (X * Y), idx % (X * Y)


def gather_cells(flat: torch.Tensor, cells: torch.Tensor) -> torch.Tensor:
    """``flat [B, C, X * Y]``, ``cells (B, Q)`` -> ``[B, C, Q]``."""
    return flat.gather(2, cells.unsqueeze(1).expand(-1, flat.shape[1], -1))


# ---- modules -------------------------------------------------------------------------------------------
class PositionEmbeddingLearned(nn.Module):
    """``(B, N, 2)`` positions -> ``[B, C, N]``: Conv1d(2, C) -> BN1d -> ReLU -> Conv1d(C, C)."""

    def __init__(self, channels: int, bn_momentum: float = 0.1, in_dims: int = 2):
        super().__init__()
        self.position_embedding_head = nn.Sequential(
            nn.Conv1d(in_dims, channels, kernel_size=1),
            nn.BatchNorm1d(channels, momentum=bn_momentum),
            nn.ReLU(),
            nn.Conv1d(channels, channels, kernel_size=1),
        )

    def forward(self, pos: torch.Tensor) -> torch.Tensor:
        return self.position_embedding_head(pos.transpose(1, 2))


class TransFusionDecoderLayer(nn.Module):
    """One post-norm decoder layer (§4.2): self-attention, cross-attention to the BEV map, ReLU FFN."""

    def __init__(self, d: int, num_heads: int, ffn: int, dropout: float, bn_momentum: float = 0.1):
        super().__init__()
        self.self_attn = nn.MultiheadAttention(d, num_heads, dropout=dropout, batch_first=True)
        self.multihead_attn = nn.MultiheadAttention(d, num_heads, dropout=dropout, batch_first=True)
        self.linear1 = nn.Linear(d, ffn)
        self.linear2 = nn.Linear(ffn, d)
        self.norm1, self.norm2, self.norm3 = nn.LayerNorm(d), nn.LayerNorm(d), nn.LayerNorm(d)
        self.dropout, self.dropout1, self.dropout2, self.dropout3 = (nn.Dropout(dropout) for _ in range(4))
        self.self_posembed = PositionEmbeddingLearned(d, bn_momentum)
        self.cross_posembed = PositionEmbeddingLearned(d, bn_momentum)

    def forward(
        self, query: torch.Tensor, bev: torch.Tensor, query_pos: torch.Tensor, bev_pos: torch.Tensor
    ) -> torch.Tensor:
        """``query [B, d, Q]``, ``bev [B, d, X*Y]``, ``query_pos (B, Q, 2)``, ``bev_pos (1 or B, X*Y, 2)``
        -> ``[B, d, Q]``."""
        q_pe = self.self_posembed(query_pos).transpose(1, 2)  # (B, Q, d)
        k_pe = self.cross_posembed(bev_pos).transpose(1, 2)  # (1 or B, X*Y, d)
        kv = bev.transpose(1, 2) + k_pe  # (B, X*Y, d): keys and values both carry the position
        x = query.transpose(1, 2)  # (B, Q, d)
        q = x + q_pe  # self-attention: q = k = v = query + its position embedding
        x = self.norm1(x + self.dropout1(self.self_attn(q, q, q, need_weights=False)[0]))
        x = self.norm2(x + self.dropout2(self.multihead_attn(x + q_pe, kv, kv, need_weights=False)[0]))
        x = self.norm3(x + self.dropout3(self.linear2(self.dropout(F.relu(self.linear1(x))))))
        return x.transpose(1, 2)


class PredictionHeads(nn.Module):
    """Per output: Conv1d(d, head_conv, no bias) -> BN1d -> ReLU -> Conv1d(head_conv, n). ``[B, d, Q]`` ->
    ``{name: [B, n, Q]}``."""

    def __init__(self, d: int, head_conv: int, outputs: tuple[tuple[str, int], ...], bn_momentum: float = 0.1):
        super().__init__()
        self.heads = nn.ModuleDict(
            {
                name: nn.Sequential(
                    nn.Conv1d(d, head_conv, kernel_size=1, bias=False),
                    nn.BatchNorm1d(head_conv, momentum=bn_momentum),
                    nn.ReLU(),
                    nn.Conv1d(head_conv, n, kernel_size=1),
                )
                for name, n in outputs
            }
        )

    def forward(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        return {name: head(x) for name, head in self.heads.items()}


class TransFusionHead(nn.Module):
    """The TransFusion-L head. ``coder`` (a :class:`~unim2ae.downstream.detection.box_coder.BoxCoder`) gives the
    feature map size ``(X, Y)`` and decodes boxes in :meth:`predict`."""

    def __init__(self, cfg: TransFusionHeadConfig, in_channels: int, coder):
        super().__init__()
        self.cfg = cfg
        self.coder = coder
        self.in_channels = in_channels
        self.feature_size: tuple[int, int] = tuple(int(n) for n in coder.feature_size)  # type: ignore[assignment]
        d, K, m = cfg.hidden_channel, NUM_CLASSES, cfg.bn_momentum
        if cfg.num_proposals > K * self.feature_size[0] * self.feature_size[1]:
            raise ValueError(f"TransFusionHead: {cfg.num_proposals} proposals exceed {K} classes x {self.feature_size}")
        self.shared_conv = nn.Conv2d(in_channels, d, kernel_size=3, padding=1, bias=True)
        self.heatmap_head = nn.Sequential(
            nn.Conv2d(d, d, kernel_size=3, padding=1, bias=False),
            nn.BatchNorm2d(d, momentum=m),
            nn.ReLU(),
            nn.Conv2d(d, K, kernel_size=3, padding=1),
        )
        self.class_encoding = nn.Conv1d(K, d, kernel_size=1)
        self.decoder = nn.ModuleList([TransFusionDecoderLayer(d, cfg.num_heads, cfg.ffn_channel, cfg.dropout, m)])
        self.prediction_heads = nn.ModuleList(
            [PredictionHeads(d, cfg.head_conv, (*REGRESSION_HEADS, ("heatmap", K)), m)]
        )
        self.register_buffer("bev_pos", bev_cell_centers(self.feature_size), persistent=False)  # (X*Y, 2)
        self.init_weights()

    def init_weights(self) -> None:
        """§4.8: xavier-uniform on the decoder's >= 2-D parameters; the ConvModule-built convs (heatmap conv,
        first conv of every prediction FFN; bias-free) Kaiming-normal fan-out; everything else PyTorch's."""
        for p in self.decoder.parameters():
            if p.dim() > 1:
                nn.init.xavier_uniform_(p)
        convmodules = [self.heatmap_head[0]] + [h[0] for ph in self.prediction_heads for h in ph.heads.values()]
        for conv in convmodules:
            nn.init.kaiming_normal_(conv.weight, mode="fan_out", nonlinearity="relu")
        for mod in self.modules():
            if isinstance(mod, nn.modules.batchnorm._BatchNorm):
                mod.momentum = self.cfg.bn_momentum
        if self.cfg.heatmap_init_bias is not None:
            with torch.no_grad():
                self.heatmap_head[-1].bias.fill_(self.cfg.heatmap_init_bias)
                for ph in self.prediction_heads:
                    ph.heads["heatmap"][-1].bias.fill_(self.cfg.heatmap_init_bias)

    def forward(self, feats: torch.Tensor) -> TransFusionOutput:
        """``feats [B, in_channels, X, Y]`` (the BEV decoder output) -> :class:`TransFusionOutput` (§4.3)."""
        if feats.dim() != 4 or feats.shape[1] != self.in_channels:
            raise ValueError(f"TransFusionHead: expected [B, {self.in_channels}, X, Y], got {tuple(feats.shape)}")
        X, Y = feats.shape[2:]
        if (X, Y) != self.feature_size:
            raise ValueError(f"TransFusionHead: feature map {(X, Y)} != the coder's feature_size {self.feature_size}")
        K, Q = NUM_CLASSES, self.cfg.num_proposals
        lidar = self.shared_conv(feats)  # [B, d, X, Y]
        lidar_flat = lidar.flatten(2)  # [B, d, X*Y], flat cell ix * Y + iy
        dense_heatmap = self.heatmap_head(lidar)  # [B, K, X, Y] logits

        with torch.no_grad(), torch.autocast(device_type=feats.device.type, enabled=False):
            prob = local_max_filter(
                dense_heatmap.detach().float().sigmoid(), self.cfg.nms_kernel_size, self.cfg.unsuppressed_class_ids
            )
            labels, cells = top_proposals(prob, Q)  # (B, Q) each
            query_heatmap_score = gather_cells(prob.flatten(2), cells)  # [B, K, Q]
            query_pos = self.bev_pos[cells]  # (B, Q, 2) fp32

        one_hot = F.one_hot(labels, K).transpose(1, 2).to(lidar_flat.dtype)  # [B, K, Q]
        query = gather_cells(lidar_flat, cells) + self.class_encoding(one_hot)  # [B, d, Q]
        query = self.decoder[0](query, lidar_flat, query_pos, self.bev_pos.unsqueeze(0))
        pred = {k: v.float() for k, v in self.prediction_heads[0](query).items()}
        return TransFusionOutput(
            center=pred["center"] + query_pos.transpose(1, 2),
            height=pred["height"],
            dim=pred["dim"],
            rot=pred["rot"],
            vel=pred["vel"],
            heatmap=pred["heatmap"],
            query_labels=labels,
            query_heatmap_score=query_heatmap_score,
            query_pos=query_pos,
            dense_heatmap=dense_heatmap.float(),
        )

    def predict(self, out: TransFusionOutput) -> list[Detections]:
        return predict(out, self.coder)


def predict(out: TransFusionOutput, coder) -> list[Detections]:
    """Test-time boxes (§4.7): per proposal, score = sigmoid(heatmap) x query_heatmap_score at the proposal's own
    class, label = that class; decode; keep centres inside ``coder``'s post-centre range. No NMS, no threshold.

    Returns one :class:`Detections` per sample (``boxes (M, 9)`` fp32, M <= Q), in proposal order.
    """
    with torch.autocast(device_type=out.heatmap.device.type, enabled=False):
        labels = out.query_labels  # (B, Q)
        score = out.heatmap.float().sigmoid() * out.query_heatmap_score.float()  # [B, K, Q]
        scores = score.gather(1, labels.unsqueeze(1)).squeeze(1)  # (B, Q): the other classes are masked out
        boxes = coder.decode(out.box_code().float())  # (B, Q, 9)
        keep = coder.in_post_center_range(boxes)  # (B, Q) bool
    return [
        Detections(boxes=boxes[b][keep[b]], scores=scores[b][keep[b]], labels=labels[b][keep[b]])
        for b in range(boxes.shape[0])
    ]
