"""3-D object detection: box coding, IoU, target assignment, the TransFusion head, losses and nuScenes evaluation.

Box convention everywhere in this package (the project's, docs/data.md): a box tensor is ``(M, 9)`` fp32
``(x, y, z, l, w, h, yaw, vx, vy)`` in the key LiDAR frame, ``z`` the box centre, ``l`` along the heading,
``yaw`` counter-clockwise from +x. The official code's mmdet3d 0.x layout (``w, l, h``, ``z`` bottom,
``theta = -yaw - pi/2``) appears only at the checkpoint-interop boundary (docs/fidelity.md).
"""
