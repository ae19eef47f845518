"""The frame-task error of ``mink.FrameTask`` on raw MuJoCo arrays.

For the end-effector frame ``b`` at world pose ``T_wb`` and a target ``T_wt``, mink's frame task
uses the error ``e = log(T_wb^-1 T_wt)`` (a body twist, translation first: ``SE3.minus``) and the
jacobian ``J_e = -jlog(T_tb) @ blockdiag(R_wb^T, R_wb^T) J``, with ``J`` MuJoCo's world-aligned
jacobian and ``jlog`` the inverse right jacobian of SE(3). ``frame_error_and_jlog`` returns
``(e, jlog(T_tb))`` with mink's own kernels (compiled when mink has them, else its numpy ``SE3``);
poses are ``wxyz_xyz`` (quaternion w x y z, then position).
"""

from __future__ import annotations

import numpy as np
from mink.lie import SE3, SO3
from mink.tasks import frame_task as _mink_frame_task

# mink's compiled Lie ops, or None when mink runs its numpy fallback (old builds, MINK_DISABLE_NATIVE).
_NATIVE = getattr(_mink_frame_task, "_native", None)


def _native_error_and_jlog(
    target_wxyz_xyz: np.ndarray, xmat: np.ndarray, xpos: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    frame = _NATIVE.xmat_xpos_to_wxyz_xyz(xmat, xpos)
    error = _NATIVE.se3_rminus(target_wxyz_xyz, frame)
    jlog = _NATIVE.se3_jlog(_NATIVE.se3_inverse_multiply(target_wxyz_xyz, frame))
    return error, jlog


def _numpy_error_and_jlog(
    target_wxyz_xyz: np.ndarray, xmat: np.ndarray, xpos: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    frame = SE3.from_rotation_and_translation(SO3.from_matrix(np.reshape(xmat, (3, 3))), np.asarray(xpos))
    target = SE3(wxyz_xyz=np.asarray(target_wxyz_xyz))
    return target.minus(frame), (target.inverse() @ frame).jlog()


# ``(log(T_wb^-1 T_wt), jlog(T_wt^-1 T_wb))`` for a frame at rotation ``xmat`` (9,) and position
# ``xpos`` (3,) in the world and a target pose ``target_wxyz_xyz`` (7,): mink's kernels.
frame_error_and_jlog = _native_error_and_jlog if _NATIVE is not None else _numpy_error_and_jlog
