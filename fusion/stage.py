"""Rotation stage: an axis (direction and a point on it) and the rigid poses of its captures.

Frames and conventions
----------------------
Every pose here is a 4x4 rigid transform ``T`` that maps points of a *capture frame* (the camera
frame of the capture taken at stage angle ``theta``) into the *reference frame* (the camera frame
of a capture taken at stage angle 0): ``x_ref = R x_cap + t``. The axis is given in the
reference frame; it is the same line in every capture frame, because a rotation about an axis
maps that axis onto itself. Angles are right-handed about ``axis_direction`` and in degrees.

Two uses of the same stage, which differ only in who rotates:

``mode="camera_on_stage"`` (pan)
    The camera sits on the stage. At angle ``theta`` the camera has turned by ``+theta`` about the
    axis, so a point seen in that capture maps to the reference frame by the same rotation about
    the axis line: ``T(theta) = Tr(p) Rot(a, +theta) Tr(-p)``.
``mode="object_on_turntable"``
    The camera is fixed and the object turns by ``+theta`` on a turntable. To bring a capture back
    onto the object as it stood at angle 0 one undoes the turn:
    ``T(theta) = Tr(p) Rot(a, -theta) Tr(-p)``.

Here ``Tr(p)`` is a translation by the axis point ``p`` and ``Rot(a, theta)`` the rotation by
``theta`` about the unit vector ``a`` (Rodrigues). The axis point is stored as the point of the
axis closest to the reference origin (any point of the line gives the same poses).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

from ._checks import as_angles, as_poses, as_unit_vector

__all__ = [
    "Mode",
    "RotationStage",
    "StageFit",
    "fit_stage_to_poses",
    "noisy_angles",
    "rotation_about_axis",
]

Mode = Literal["camera_on_stage", "object_on_turntable"]
_MODES: tuple[str, ...] = ("camera_on_stage", "object_on_turntable")


def rotation_about_axis(axis: ArrayLike, angle_rad: ArrayLike, /) -> NDArray[np.float64]:
    """Rotation matrices about a unit axis (Rodrigues' formula).

    Parameters
    ----------
    axis : array_like of shape (3,)
        Unit rotation axis (not re-normalised).
    angle_rad : array_like of shape (n,) or scalar
        Right-handed rotation angles in radians.

    Returns
    -------
    ndarray of shape (n, 3, 3) or (3, 3)
        One rotation matrix per angle; (3, 3) for a scalar angle.

    Examples
    --------
    >>> r = rotation_about_axis([0.0, 0.0, 1.0], np.pi / 2)
    >>> np.round(r @ [1.0, 0.0, 0.0], 12) + 0.0
    array([0., 1., 0.])
    """
    a = np.asarray(axis, dtype=np.float64)
    theta = np.asarray(angle_rad, dtype=np.float64)
    k = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    s = np.sin(theta)[..., None, None]
    c = np.cos(theta)[..., None, None]
    return np.eye(3) + s * k + (1.0 - c) * (k @ k)


@dataclass(frozen=True, eq=False)
class RotationStage:
    """A rotation stage: axis direction, a point on the axis, and who rotates.

    Parameters
    ----------
    axis_direction : array_like of shape (3,)
        Direction of the rotation axis in the reference frame; normalised on construction.
    axis_point_m : array_like of shape (3,)
        Any point of the axis in the reference frame, in m (for a pan: the lever arm from the
        camera centre to the axis). Stored as the point of the axis closest to the origin.
    mode : {"camera_on_stage", "object_on_turntable"}
        Who rotates: see the module docstring for the exact pose formulas.

    Examples
    --------
    >>> stage = RotationStage([0, 1, 0], [0.0, 0.0, -0.05])
    >>> pose = stage.pose(90.0)
    >>> np.round(pose[:3, :3] @ [0.0, 0.0, 1.0], 12) + 0.0   # the optical axis turned to +x
    array([1., 0., 0.])
    """

    axis_direction: NDArray[np.float64]
    axis_point_m: NDArray[np.float64]
    mode: Mode = "camera_on_stage"

    def __post_init__(self) -> None:
        a = as_unit_vector(self.axis_direction, "axis_direction")
        p = np.asarray(self.axis_point_m, dtype=np.float64)
        if p.shape != (3,) or not np.isfinite(p).all():
            msg = f"axis_point_m must be a finite 3-vector in m, got {self.axis_point_m!r}"
            raise ValueError(msg)
        if self.mode not in _MODES:
            msg = f"mode must be one of {_MODES}, got {self.mode!r}"
            raise ValueError(msg)
        p = p - float(p @ a) * a
        a.setflags(write=False)
        p.setflags(write=False)
        object.__setattr__(self, "axis_direction", a)
        object.__setattr__(self, "axis_point_m", p)

    @property
    def sign(self) -> float:
        """Sign of the pose rotation: +1 ``camera_on_stage``, -1 ``object_on_turntable``."""
        return 1.0 if self.mode == "camera_on_stage" else -1.0

    def poses(self, angles_deg: ArrayLike, /) -> NDArray[np.float64]:
        """Poses of captures at the given stage angles.

        Parameters
        ----------
        angles_deg : array_like of shape (n,)
            Stage angles in degrees.

        Returns
        -------
        ndarray of shape (n, 4, 4)
            ``poses[i]`` maps points of capture ``i`` (its camera frame) into the reference frame.

        Examples
        --------
        >>> poses = RotationStage([0, 0, 1], [1.0, 0.0, 0.0]).poses([0.0, 180.0])
        >>> poses.shape
        (2, 4, 4)
        >>> (np.round(poses[1, :3, 3], 12) + 0.0).tolist()  # half a turn about x = 1: 0 -> x = 2
        [2.0, 0.0, 0.0]
        """
        theta = np.deg2rad(as_angles(angles_deg, "angles_deg")) * self.sign
        rot = rotation_about_axis(self.axis_direction, theta)
        out = np.zeros((theta.size, 4, 4))
        out[:, :3, :3] = rot
        out[:, :3, 3] = self.axis_point_m - rot @ self.axis_point_m
        out[:, 3, 3] = 1.0
        return out

    def pose(self, angle_deg: float, /) -> NDArray[np.float64]:
        """Pose (4x4) of the capture at one stage angle in degrees; see :meth:`poses`."""
        return self.poses([angle_deg])[0]

    def perturbed(
        self,
        *,
        tilt_deg: float = 0.0,
        shift_m: float = 0.0,
        seed: int | np.random.Generator | None = None,
    ) -> RotationStage:
        """A misaligned copy of this stage, for simulations.

        The axis direction is tilted by exactly ``tilt_deg`` towards a random direction
        perpendicular to it, and the axis is moved by exactly ``shift_m`` along a random direction
        perpendicular to the new axis.

        Parameters
        ----------
        tilt_deg : float
            Angle between the new and the old axis direction, in degrees.
        shift_m : float
            Distance between the old axis point and the new axis line, in m.
        seed : int or numpy.random.Generator, optional
            Random source for the two directions.

        Returns
        -------
        RotationStage
            Same mode, misaligned axis.
        """
        if not (np.isfinite(tilt_deg) and np.isfinite(shift_m)):
            msg = f"tilt_deg and shift_m must be finite, got {tilt_deg=}, {shift_m=}"
            raise ValueError(msg)
        rng = np.random.default_rng(seed)
        a = self.axis_direction
        u1, u2 = perpendicular_basis(a)
        phi = rng.uniform(0.0, 2.0 * np.pi)
        tilt_dir = np.cos(phi) * u1 + np.sin(phi) * u2
        tilt = np.deg2rad(tilt_deg)
        a_new = np.cos(tilt) * a + np.sin(tilt) * tilt_dir
        v1, v2 = perpendicular_basis(a_new)
        psi = rng.uniform(0.0, 2.0 * np.pi)
        p_new = self.axis_point_m + shift_m * (np.cos(psi) * v1 + np.sin(psi) * v2)
        return RotationStage(a_new, p_new, self.mode)

    def axis_angle_to_deg(self, other: RotationStage, /) -> float:
        """Angle in degrees between this stage's axis direction and another's (signs matter)."""
        c = float(np.clip(self.axis_direction @ other.axis_direction, -1.0, 1.0))
        return float(np.rad2deg(np.arccos(c)))

    def axis_distance_to_m(self, other: RotationStage, /) -> float:
        """Distance in m from the other stage's axis point to this stage's axis line."""
        d = other.axis_point_m - self.axis_point_m
        return float(np.linalg.norm(d - (d @ self.axis_direction) * self.axis_direction))

    def __repr__(self) -> str:
        a = np.array2string(self.axis_direction, precision=6)
        p = np.array2string(self.axis_point_m, precision=6)
        return f"RotationStage(axis_direction={a}, axis_point_m={p}, mode={self.mode!r})"


def perpendicular_basis(a: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Two unit vectors that make a right-handed orthonormal basis ``(u1, u2, a)``."""
    helper = np.array([1.0, 0.0, 0.0]) if abs(a[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u1 = np.cross(helper, a)
    u1 /= np.linalg.norm(u1)
    u2 = np.cross(a, u1)
    return u1, u2


def noisy_angles(
    angles_deg: ArrayLike, /, *, sigma_deg: float, seed: int | np.random.Generator | None = None
) -> NDArray[np.float64]:
    """Encoder angles plus independent Gaussian errors, for simulations.

    Parameters
    ----------
    angles_deg : array_like of shape (n,)
        Nominal angles in degrees.
    sigma_deg : float
        Standard deviation of the angle error in degrees (>= 0).
    seed : int or numpy.random.Generator, optional
        Random source.

    Returns
    -------
    ndarray of shape (n,)
        ``angles_deg + N(0, sigma_deg^2)``.

    Examples
    --------
    >>> a = noisy_angles([0.0, 10.0, 20.0], sigma_deg=0.1, seed=1)
    >>> bool(np.all(np.abs(a - [0.0, 10.0, 20.0]) < 1.0))  # within 10 sigma of the nominal
    True
    >>> np.array_equal(a, noisy_angles([0.0, 10.0, 20.0], sigma_deg=0.1, seed=1))  # same seed
    True
    """
    base = as_angles(angles_deg, "angles_deg")
    if not (np.isfinite(sigma_deg) and sigma_deg >= 0):
        msg = f"sigma_deg must be finite and >= 0, got {sigma_deg!r}"
        raise ValueError(msg)
    rng = np.random.default_rng(seed)
    return base + rng.normal(0.0, sigma_deg, base.shape)


@dataclass(frozen=True, eq=False)
class StageFit:
    """A rotation stage fitted to a set of poses (see :func:`fit_stage_to_poses`).

    Attributes
    ----------
    stage : RotationStage
        Fitted axis and mode.
    angles_deg : ndarray of shape (n,)
        Fitted stage angle of every pose, in degrees, in (-180, 180].
    rotation_rms_deg : float
        RMS angle between each pose's rotation and the stage's rotation at its fitted angle.
    translation_rms_m : float
        RMS distance between each pose's translation and the stage's.
    """

    stage: RotationStage
    angles_deg: NDArray[np.float64]
    rotation_rms_deg: float
    translation_rms_m: float


def fit_stage_to_poses(
    poses: ArrayLike,
    /,
    *,
    mode: Mode = "camera_on_stage",
    axis_hint: ArrayLike | None = None,
) -> StageFit:
    """Fit one rotation axis and per-pose angles to a set of rigid poses.

    Parameters
    ----------
    poses : array_like of shape (n, 4, 4)
        Poses that map each capture into the reference frame (same convention as
        :meth:`RotationStage.poses`). At least one pose must rotate by more than 0.01 deg.
    mode : {"camera_on_stage", "object_on_turntable"}
        Who rotates; fixes the sign of the returned angles.
    axis_hint : array_like of shape (3,), optional
        A rotation axis sign is arbitrary (``Rot(a, t) = Rot(-a, -t)``); the fitted axis is turned
        to agree with this direction. Without it, the axis is chosen so that the mean angle is >= 0.

    Returns
    -------
    StageFit
        The stage, the angles and how well the poses fit it.

    Notes
    -----
    The direction is the principal direction of the poses' rotation vectors (each is
    ``sign * theta_i * a``). The axis point ``p`` solves ``t_i = (I - R_i) p`` for all poses in the
    least-squares sense; its component along the axis is undetermined and set to 0 (minimum norm).

    Examples
    --------
    Poses of a known stage give the stage back:

    >>> stage = RotationStage([0.0, 1.0, 0.0], [0.0, 0.0, 0.5])
    >>> fit = fit_stage_to_poses(stage.poses([0.0, 10.0, 20.0]))
    >>> np.round(fit.angles_deg, 9).tolist()
    [0.0, 10.0, 20.0]
    >>> (np.round(fit.stage.axis_point_m, 9) + 0.0).tolist()
    [0.0, 0.0, 0.5]
    >>> round(fit.stage.axis_angle_to_deg(stage), 9)
    0.0
    >>> fit.rotation_rms_deg < 1e-9, fit.translation_rms_m < 1e-12
    (True, True)
    """
    arr = as_poses(poses, "poses")
    if mode not in _MODES:
        msg = f"mode must be one of {_MODES}, got {mode!r}"
        raise ValueError(msg)
    sign = 1.0 if mode == "camera_on_stage" else -1.0
    rotvec = Rotation.from_matrix(arr[:, :3, :3]).as_rotvec()
    if float(np.linalg.norm(rotvec, axis=1).max()) < np.deg2rad(0.01):
        msg = "poses: no pose rotates by more than 0.01 deg, so the axis cannot be fitted"
        raise ValueError(msg)
    _, _, vt = np.linalg.svd(rotvec, full_matrices=False)
    a = vt[0]
    if axis_hint is not None:
        if float(a @ as_unit_vector(axis_hint, "axis_hint")) < 0:
            a = -a
    elif float(np.mean(rotvec @ a)) * sign < 0:
        a = -a
    angles = np.rad2deg(sign * (rotvec @ a))
    rot = rotation_about_axis(a, np.deg2rad(angles) * sign)
    lhs = (np.eye(3) - rot).reshape(-1, 3)
    p = np.linalg.lstsq(lhs, arr[:, :3, 3].reshape(-1), rcond=None)[0]
    stage = RotationStage(a, p, mode)
    model = stage.poses(angles)
    rel = np.einsum("nji,njk->nik", model[:, :3, :3], arr[:, :3, :3])
    rot_err = np.linalg.norm(Rotation.from_matrix(rel).as_rotvec(), axis=1)
    trans_err = np.linalg.norm(model[:, :3, 3] - arr[:, :3, 3], axis=1)
    return StageFit(
        stage=stage,
        angles_deg=angles,
        rotation_rms_deg=float(np.rad2deg(np.sqrt(np.mean(rot_err**2)))),
        translation_rms_m=float(np.sqrt(np.mean(trans_err**2))),
    )
