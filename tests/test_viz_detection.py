"""viz_detection: box corners and edge projection by hand, pixel colours of the rendered pictures, PNGs."""

from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest
import torch
from PIL import Image

from unim2ae import viz_detection as vd
from unim2ae.data.nuscenes import CAMERAS
from unim2ae.downstream.detection.classes import DETECTION_CLASSES
from unim2ae.downstream.detection.iou import box_corners_bev

CAR, BUS, PED = (DETECTION_CLASSES.index(n) for n in ("car", "bus", "pedestrian"))
W, H = 100, 80


def box(x, y, z, l, w, h, yaw=0.0):
    return [x, y, z, l, w, h, yaw, 0.0, 0.0]


def pinhole_forward(fx=100.0, cx=50.0, cy=40.0) -> torch.Tensor:
    """A camera at the LiDAR origin looking along +x: camera (right, down, depth) = (-y, -z, x)."""
    k = torch.tensor([[fx, 0, cx, 0], [0, fx, cy, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])
    r = torch.tensor([[0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0], [0, 0, 0, 1.0]])
    return k @ r


def rgb(fig) -> np.ndarray:
    fig.canvas.draw()
    return np.asarray(fig.canvas.buffer_rgba())[..., :3].astype(int)


def pixel(fig, ax, x, y) -> tuple[int, int]:
    """(row, col) of the figure buffer at data point (x, y) of ``ax``."""
    dx, dy = ax.transData.transform((x, y))
    return int(round(fig.bbox.height - dy)), int(round(dx))


def near(buf, rc, colour, tol=40, r=2) -> bool:
    row, col = rc
    win = buf[row - r: row + r + 1, col - r: col + r + 1]
    return bool((np.abs(win - np.asarray(colour)).max(axis=-1) <= tol).any())


def hex_rgb(h: str) -> tuple[int, int, int]:
    return tuple(int(h[i: i + 2], 16) for i in (1, 3, 5))


# ---- geometry ---------------------------------------------------------------------------------
def test_box_corners_by_hand_yaw_0_and_half_pi():
    boxes = torch.tensor([box(10, 5, 1, 4, 2, 1.5, 0.0), box(0, 0, 0, 4, 2, 2, math.pi / 2)])
    c = vd.box_corners_3d(boxes)
    assert c.shape == (2, 8, 3) and c.dtype == torch.float32
    # yaw 0: front = +x, left = +y; bottom front-left, rear-left, rear-right, front-right, then the top
    want0 = [[12, 6, 0.25], [8, 6, 0.25], [8, 4, 0.25], [12, 4, 0.25],
             [12, 6, 1.75], [8, 6, 1.75], [8, 4, 1.75], [12, 4, 1.75]]
    # yaw pi/2: front = +y, left = -x
    want1 = [[-1, 2, -1], [-1, -2, -1], [1, -2, -1], [1, 2, -1],
             [-1, 2, 1], [-1, -2, 1], [1, -2, 1], [1, 2, 1]]
    torch.testing.assert_close(c, torch.tensor([want0, want1], dtype=torch.float32), atol=1e-5, rtol=0)


def test_box_corners_follow_corner_order_and_box_corners_bev():
    torch.manual_seed(1)
    boxes = torch.randn(20, 9) * 10
    boxes[:, 3:6] = boxes[:, 3:6].abs() + 0.1
    c = vd.box_corners_3d(boxes)
    torch.testing.assert_close(c[:, :4, :2], box_corners_bev(boxes))
    torch.testing.assert_close(c[:, 4:, :2], c[:, :4, :2])
    # brute force: centre + Rz(yaw) (signs * size / 2)
    signs = torch.tensor(vd.CORNER_ORDER, dtype=torch.float32)
    local = signs * boxes[:, None, 3:6] / 2
    cos, sin = boxes[:, 6].cos()[:, None], boxes[:, 6].sin()[:, None]
    want = torch.stack([cos * local[..., 0] - sin * local[..., 1], sin * local[..., 0] + cos * local[..., 1],
                        local[..., 2]], dim=-1) + boxes[:, None, :3]
    torch.testing.assert_close(c, want, atol=1e-4, rtol=1e-5)
    # every edge of BOX_EDGES has the length of one box dimension
    edges = torch.tensor(vd.BOX_EDGES)
    lengths = (c[:, edges[:, 0]] - c[:, edges[:, 1]]).norm(dim=-1)  # (M, 12)
    dims = boxes[:, None, 3:6]
    assert ((lengths[..., None] - dims).abs().amin(dim=-1) < 1e-3).all()


def test_box_corners_fp32_under_bf16_autocast_and_input_untouched():
    torch.manual_seed(0)
    boxes = torch.randn(7, 9) * 5
    boxes[:, 3:6] = boxes[:, 3:6].abs() + 0.5
    before = boxes.clone()
    ref = vd.box_corners_3d(boxes)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        got = vd.box_corners_3d(boxes)
        seg, vis = vd.project_box_edges(boxes, pinhole_forward(), W, H)
    assert got.dtype == torch.float32 and seg.dtype == torch.float32
    torch.testing.assert_close(got, ref)
    seg_ref, vis_ref = vd.project_box_edges(boxes, pinhole_forward(), W, H)
    torch.testing.assert_close(seg[vis], seg_ref[vis_ref])
    torch.testing.assert_close(boxes, before)
    torch.testing.assert_close(vd.box_corners_3d(boxes.double()), ref)  # any float dtype in, fp32 out
    with pytest.raises(ValueError, match=r"\(M, 9\)"):
        vd.box_corners_3d(torch.zeros(3, 6))


def test_clip_segments_agrees_with_dense_sampling():
    torch.manual_seed(0)
    seg = torch.rand(400, 2, 2) * torch.tensor([3 * W, 3 * H]) - torch.tensor([W, H])
    seg[:5, :, 0] = seg[:5, :1, 0]  # vertical segments (p = 0 on the u sides)
    seg[5:10, :, 1] = seg[5:10, :1, 1]  # horizontal
    clipped, keep = vd.clip_segments(seg, W, H)
    t = torch.linspace(0, 1, 2001)[:, None]
    for s, c, k in zip(seg, clipped, keep, strict=True):
        pts = s[0] + t * (s[1] - s[0])
        inside = (pts[:, 0] >= 0) & (pts[:, 0] <= W) & (pts[:, 1] >= 0) & (pts[:, 1] <= H)
        if not k:
            assert not inside.any()
            continue
        lo, hi = pts[inside][0], pts[inside][-1]  # first and last sampled points inside
        step = (s[1] - s[0]).norm() / 2000
        assert torch.allclose(c[0], lo, atol=float(step) + 1e-3) and torch.allclose(c[1], hi, atol=float(step) + 1e-3)
    inside_seg = torch.tensor([[[10.0, 10.0], [20.0, 30.0]]])
    torch.testing.assert_close(vd.clip_segments(inside_seg, W, H)[0], inside_seg)


def test_projected_corner_lands_on_the_hand_computed_pixel():
    l2i = pinhole_forward()
    seg, vis = vd.project_box_edges(torch.tensor([box(10, 0, 0, 2, 2, 2)]), l2i, W, H)
    assert vis.all()
    # edge 3 joins corner 3 (11, -1, -1) to corner 0 (11, 1, -1): u = 50 - 100 y / x, v = 40 - 100 z / x
    a, b = 100 / 11, 100 / 9
    assert vd.BOX_EDGES[3] == (3, 0)
    torch.testing.assert_close(seg[0, 3], torch.tensor([[50 + a, 40 + a], [50 - a, 40 + a]]))
    # rear top-right corner 6 = (9, -1, 1) closes the top ring (edge (6, 7) starts there)
    torch.testing.assert_close(seg[0, 6, 0], torch.tensor([50 + b, 40 - b]))


def test_edges_behind_the_camera_are_not_drawn():
    l2i = pinhole_forward()
    seg, vis = vd.project_box_edges(torch.tensor([box(-10, 0, 0, 2, 2, 2)]), l2i, W, H)
    assert not vis.any()
    # a box across the camera plane (x from -0.5 to 1.5): only the 4 front-face edges have both ends in front
    _, vis = vd.project_box_edges(torch.tensor([box(0.5, 0, 0, 2, 0.5, 0.5)]), l2i, W, H)
    front_face = [i for i, (a, b) in enumerate(vd.BOX_EDGES) if {a, b} <= {0, 3, 4, 7}]
    assert vis[0].nonzero().flatten().tolist() == front_face
    # in the picture: the behind box leaves its camera panel's image untouched, the front box draws black
    imgs = torch.ones(2, 3, H, W)
    behind = torch.tensor([box(-10, 0, 0, 2, 2, 2)])
    fig = vd.camera_detections_figure(imgs, torch.stack([l2i, l2i]), behind, torch.tensor([CAR]), ["a", "b"])
    assert sum(len(c.get_segments()) for ax in fig.axes[:2] for c in ax.collections) == 0
    flip_depth = torch.diag(torch.tensor([1.0, 1, -1, 1])) @ l2i
    fig = vd.camera_detections_figure(imgs, torch.stack([l2i, flip_depth]), torch.tensor([box(10, 0, 0, 2, 2, 2)]),
                                      torch.tensor([CAR]), ["ahead", "mirrored"])
    buf = rgb(fig)
    rc = pixel(fig, fig.axes[0], 50.0, 40 + 100 / 11)  # middle of the bottom front edge
    assert near(buf, rc, (0, 0, 0), tol=60)
    assert not near(buf, pixel(fig, fig.axes[1], 50.0, 40 + 100 / 11), (0, 0, 0), tol=60, r=4)  # depth < 0 there


# ---- pictures ---------------------------------------------------------------------------------
def test_bev_has_gt_colour_on_the_box_only_and_predictions_in_their_class_colour():
    torch.manual_seed(0)
    pts = torch.rand(3000, 4) * 80 - 40
    gt = torch.tensor([box(20, 10, 0, 6, 3, 2)])
    pred = torch.tensor([box(-20, -15, 0, 6, 3, 2, 0.3), box(0, -30, 0, 6, 3, 2)])
    fig = vd.bev_detections_figure(pts, gt, torch.tensor([PED]), pred, torch.tensor([0.9, 0.1]),
                                   torch.tensor([CAR, BUS]), xy_range=(-40, -40, 40, 40), score_threshold=0.3)
    ax = fig.axes[0]
    buf = rgb(fig)
    black, car, bus = (0, 0, 0), hex_rgb(vd.CLASS_COLORS[CAR]), hex_rgb(vd.CLASS_COLORS[BUS])
    for x, y in ((17, 10), (23, 10), (20, 8.5), (20, 11.5), (21.5, 10)):  # edges and the heading tick
        assert near(buf, pixel(fig, ax, x, y), black, tol=50), (x, y)
    assert not near(buf, pixel(fig, ax, 20, 12.5), black, tol=50)  # just outside the box
    assert near(buf, pixel(fig, ax, -20 + 3 * math.cos(0.3), -15 + 3 * math.sin(0.3)), car)  # front edge middle
    # every near-black pixel inside the axes lies on the GT box (±1 m); the low-score bus is not drawn
    x0, y0, x1, y1 = ax.get_window_extent().extents
    rows, cols = np.nonzero((buf <= 50).all(axis=-1))
    disp_x, disp_y = cols, fig.bbox.height - rows
    inner = (disp_x > x0 + 3) & (disp_x < x1 - 3) & (disp_y > y0 + 3) & (disp_y < y1 - 3)
    assert inner.sum() > 50
    xy = ax.transData.inverted().transform(np.stack([disp_x[inner], disp_y[inner]], axis=1))
    assert (np.abs(xy[:, 0] - 20) <= 3 + 1).all() and (np.abs(xy[:, 1] - 10) <= 1.5 + 1).all()
    inside = buf[int(fig.bbox.height - y1) + 3: int(fig.bbox.height - y0) - 3, int(x0) + 3: int(x1) - 3]
    assert not (np.abs(inside - np.asarray(bus)).max(axis=-1) <= 30).any()
    assert "1 ground-truth boxes, 1 of 2 predictions" in ax.get_title()


def test_pngs_are_written_and_show_the_cameras_in_the_car_layout(tmp_path):
    torch.manual_seed(0)
    gt = torch.tensor([box(10, 0, 0, 4, 2, 1.5), box(6, -2, 0, 0.8, 0.8, 1.8, 1.0)])
    labels = torch.tensor([CAR, PED])
    out = vd.draw_bev_detections(torch.randn(500, 5) * 10, gt, labels, gt + 0.2, torch.tensor([0.8, 0.5]), labels,
                                 tmp_path / "det" / "bev.png", xy_range=(-20, -20, 20, 20))
    img = np.asarray(Image.open(out).convert("RGB"))
    assert img.shape[0] >= 800 and img.shape[1] >= 1000 and len(np.unique(img.reshape(-1, 3), axis=0)) > 50
    imgs = (torch.rand(6, 3, H, W) * 255).to(torch.uint8)
    l2i = pinhole_forward().expand(6, 4, 4)
    fig = vd.camera_detections_figure(imgs, l2i, gt, labels, list(CAMERAS), pred_boxes=gt + 0.2,
                                      pred_scores=torch.tensor([0.8, 0.1]), pred_labels=labels)
    titles = [ax.get_title() for ax in fig.axes[:6]]
    layout = ["FRONT_LEFT", "FRONT", "FRONT_RIGHT", "BACK_LEFT", "BACK", "BACK_RIGHT"]
    assert [t.split(":")[0] for t in titles] == layout
    assert all(t.endswith("2 gt, 1 pred") for t in titles)
    out = vd.draw_camera_detections(imgs.float() / 255, l2i, gt, labels, tmp_path / "cam.png", list(CAMERAS))
    img = np.asarray(Image.open(out).convert("RGB"))
    assert img.shape[1] >= 1200 and img.std() > 20


def test_bad_inputs_raise_clear_errors(tmp_path):
    gt, l2i = torch.tensor([box(10, 0, 0, 2, 2, 2)]), pinhole_forward().expand(2, 4, 4)
    imgs = torch.rand(2, 3, H, W)
    with pytest.raises(ValueError, match="denormalize"):
        vd.camera_detections_figure(imgs * 4 - 2, l2i, gt, torch.tensor([CAR]))
    with pytest.raises(ValueError, match=r"lidar2img \(Ncam, 4, 4\)"):
        vd.camera_detections_figure(imgs, l2i[:1], gt, torch.tensor([CAR]))
    with pytest.raises(ValueError, match="labels must be in"):
        vd.camera_detections_figure(imgs, l2i, gt, torch.tensor([10]))
    with pytest.raises(ValueError, match="3 camera names for 2 images"):
        vd.camera_detections_figure(imgs, l2i, gt, torch.tensor([CAR]), ["a", "b", "c"])
    with pytest.raises(ValueError, match="1 scores for 2 predicted"):
        vd.bev_detections_figure(torch.zeros(4, 3), gt, torch.tensor([CAR]), gt.repeat(2, 1), torch.ones(1),
                                 torch.tensor([CAR, CAR]), xy_range=(-20, -20, 20, 20))
    with pytest.raises(ValueError, match=r"points must be \(P, >=3\)"):
        vd.bev_detections_figure(torch.zeros(4, 2), gt, torch.tensor([CAR]), gt, torch.ones(1),
                                 torch.tensor([CAR]), xy_range=(-20, -20, 20, 20))


def test_import_does_not_pull_matplotlib():
    code = "import sys, unim2ae.viz_detection; assert 'matplotlib' not in sys.modules, 'matplotlib imported eagerly'"
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)
