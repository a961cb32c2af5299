"""On-disk formats of the benchmarks: 7-Scenes pose/depth files, Cambridge lines, intrinsics, resizing."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from ..camera import intrinsics, scale_intrinsics
from ..geometry import matrix_to_quat, quat_conj, quat_normalize, quat_to_matrix

SEVEN_SCENES_LAYOUT = ("<root>/<scene>/seq-XX/frame-XXXXXX.color.png, frame-XXXXXX.depth.png, "
                       "frame-XXXXXX.pose.txt and <root>/<scene>/TrainSplit.txt, TestSplit.txt "
                       "(lines 'sequenceN')")
CAMBRIDGE_LAYOUT = ("<root>/<scene>/dataset_train.txt and dataset_test.txt (three header lines, then "
                    "'seqN/frameNNNNN.png X Y Z W P Q R') and the images they name")


def _hw(image_size) -> tuple[int, int]:
    if isinstance(image_size, int):
        return image_size, image_size
    h, w = image_size
    return int(h), int(w)


def _item_from_pose(T_wc: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    return T_wc[:3, 3].clone(), quat_normalize(matrix_to_quat(T_wc[:3, :3]))


def check_rigid(T, where: str = "pose", atol: float = 1e-3) -> torch.Tensor:
    """Check that ``T`` (4, 4) is rigid (R orthonormal, det +1, last row 0 0 0 1); return it as float64.

    Raises ``ValueError`` naming ``where`` and what is wrong.
    """
    T = torch.as_tensor(T, dtype=torch.float64)
    if T.shape != (4, 4):
        raise ValueError(f"{where}: a pose must be 4x4, got shape {tuple(T.shape)}")
    if not torch.isfinite(T).all():
        raise ValueError(f"{where}: the pose contains NaN or inf")
    if not torch.allclose(T[3], torch.tensor([0, 0, 0, 1.0], dtype=T.dtype), atol=atol):
        raise ValueError(f"{where}: the last row must be 0 0 0 1, got {T[3].tolist()}")
    R = T[:3, :3]
    err = (R.T @ R - torch.eye(3, dtype=T.dtype)).abs().max().item()
    if err > atol:
        raise ValueError(f"{where}: the rotation block is not orthonormal (max |R^T R - I| = {err:.3g})")
    det = torch.linalg.det(R).item()
    if abs(det - 1.0) > atol:
        raise ValueError(f"{where}: the rotation block has determinant {det:.4f}, expected +1 (a reflection?)")
    return T


def read_pose_txt(path) -> torch.Tensor:
    """Read a 7-Scenes ``frame-XXXXXX.pose.txt``: a 4x4 camera-to-world matrix (float64)."""
    path = Path(path)
    rows = []
    for lineno, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        try:
            vals = [float(v) for v in line.split()]
        except ValueError:
            raise ValueError(f"{path}, line {lineno}: expected 4 numbers, got {line.strip()!r}") from None
        if len(vals) != 4:
            raise ValueError(f"{path}, line {lineno}: expected 4 numbers, got {len(vals)}")
        rows.append(vals)
    if len(rows) != 4:
        raise ValueError(f"{path}: expected 4 lines of 4 numbers, got {len(rows)} lines")
    return check_rigid(torch.tensor(rows, dtype=torch.float64), where=str(path))


def write_pose_txt(path, T_wc) -> None:
    T = torch.as_tensor(T_wc, dtype=torch.float64)
    Path(path).write_text("\n".join("\t".join(f"{v:.9e}" for v in row) for row in T.tolist()) + "\n")


def depth_png_to_metres(depth_mm: np.ndarray) -> torch.Tensor:
    """7-Scenes depth (H, W) uint16 millimetres -> float32 metres (H, W); 0 and 65535 become 0 (invalid)."""
    d = np.asarray(depth_mm)
    if d.dtype != np.uint16:
        raise ValueError(f"depth PNG must be uint16 millimetres, got dtype {d.dtype}")
    m = d.astype(np.float32) / 1000.0
    m[(d == 0) | (d == 65535)] = 0.0
    return torch.from_numpy(m)


def metres_to_depth_png(depth_m) -> np.ndarray:
    """Metres (H, W) -> uint16 millimetres; invalid (0) stays 0, depth beyond 65.534 m becomes 0."""
    d = np.asarray(torch.as_tensor(depth_m, dtype=torch.float64))
    mm = np.round(d * 1000.0)
    mm[(d <= 0) | (mm >= 65535) | ~np.isfinite(d)] = 0
    return mm.astype(np.uint16)


#: how far from 1 the norm of a Cambridge quaternion may be (the files give 6 or more decimals, so a
#: unit quaternion written out is within 1e-5; a norm of 1.5 renormalised would move a label by up to 30 deg)
QUAT_NORM_TOL = 1e-3


def parse_cambridge_line(line: str, where: str = "line") -> tuple[str, torch.Tensor, torch.Tensor]:
    """Parse ``'seqN/frameNNNNN.png X Y Z W P Q R'`` -> (image path, centre (3,), q_cw (4,) wxyz).

    A quaternion whose norm is off 1 by more than :data:`QUAT_NORM_TOL` raises ``ValueError``
    naming ``where`` (the file and line)."""
    parts = line.split()
    if len(parts) != 8:
        raise ValueError(f"{where}: expected 'image X Y Z W P Q R' (8 fields), got {len(parts)}: {line.strip()!r}")
    try:
        vals = [float(v) for v in parts[1:]]
    except ValueError:
        raise ValueError(f"{where}: pose fields must be numbers, got {line.strip()!r}") from None
    q = torch.tensor(vals[3:], dtype=torch.float64)
    norm = q.norm().item()
    if not abs(norm - 1.0) <= QUAT_NORM_TOL:  # NaN fails too
        raise ValueError(f"{where}: the quaternion W P Q R = {' '.join(parts[4:])} has norm {norm:.6g}; a unit "
                         f"quaternion is expected (|norm - 1| <= {QUAT_NORM_TOL:g}): it is not renormalised, which "
                         "would move the label")
    return parts[0], torch.tensor(vals[:3], dtype=torch.float64), q


def cambridge_to_T_wc(centre, q_cw) -> torch.Tensor:
    """Camera-to-world (4, 4) from a Cambridge camera centre (3,) and world-to-camera quaternion (4,) wxyz.

    ``R_wc = R(q_cw)^T`` and ``t = centre`` (the centre is already in world coordinates).
    """
    R_cw = quat_to_matrix(quat_normalize(torch.as_tensor(q_cw, dtype=torch.float64)))
    T = torch.eye(4, dtype=torch.float64)
    T[:3, :3] = R_cw.T
    T[:3, 3] = torch.as_tensor(centre, dtype=torch.float64)
    return T


def T_wc_to_cambridge(T_wc) -> tuple[torch.Tensor, torch.Tensor]:
    """Inverse of :func:`cambridge_to_T_wc`: (centre (3,), q_cw (4,) wxyz with w >= 0)."""
    T = torch.as_tensor(T_wc, dtype=torch.float64)
    return T[:3, 3].clone(), quat_normalize(quat_conj(matrix_to_quat(T[:3, :3])))


def seven_scenes_intrinsics(height: int = 480, width: int = 640) -> torch.Tensor:
    """7-Scenes colour intrinsics (f = 585, c = (320, 240) at 640x480), rescaled to (height, width)."""
    return scale_intrinsics(intrinsics(585.0, 585.0, 320.0, 240.0), (480, 640), (height, width))


def resize_item(image: np.ndarray, K: torch.Tensor, hw: tuple[int, int], depth: np.ndarray | None = None):
    """Resize an HxWx3 image to ``hw`` with ``cv2.INTER_AREA`` and update ``K``; depth uses nearest
    neighbour (averaging would mix valid and invalid depths)."""
    import cv2

    h0, w0 = image.shape[:2]
    if (h0, w0) != tuple(hw):
        image = cv2.resize(image, (hw[1], hw[0]), interpolation=cv2.INTER_AREA)
        if depth is not None:
            depth = cv2.resize(depth, (hw[1], hw[0]), interpolation=cv2.INTER_NEAREST)
        K = scale_intrinsics(K, (h0, w0), hw)
    return image, K, depth


# ----------------------------------------------------------------------------- synthetic scenes

