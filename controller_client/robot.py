"""The abstract robot interface the controller runs against.

A backend (PyBullet in :mod:`sim.pybullet_robot`, UDP hardware bridge in
:mod:`controller_client.udp_backend`) reads the robot's state and accepts joint
torques. The controller never touches a backend's internals: it reads joints
and contacts by name.

Conventions (``ARCHITECTURE.md``): SI units, x forward, y left, z up. The base
orientation is a unit quaternion ``(w, x, y, z)``; linear and angular base
velocities are both expressed in the world (odom) frame. Time is the robot's
own clock in seconds (simulated steps for a simulator), never the wall clock.

Examples
--------
>>> import numpy as np
>>> s = RobotSample(
...     time_s=0.0, base_position=np.zeros(3), base_quat_wxyz=np.array([1.0, 0, 0, 0]),
...     base_linear_velocity=np.zeros(3), base_angular_velocity=np.zeros(3),
...     joint_names=("knee",), joint_positions=np.array([0.3]), joint_velocities=np.zeros(1),
...     contacts={"left_toe": True})
>>> s.q("knee"), s.in_contact("left_toe")
(0.3, True)
"""

from __future__ import annotations

import abc
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from foothold_api.errors import FootholdsError
from foothold_api.geometry import matrix_to_quat_wxyz, quat_wxyz_to_matrix

__all__ = [
    "RobotError",
    "RobotSample",
    "Robot",
    "SimulatedRobot",
    "quat_wxyz_to_matrix",
    "matrix_to_quat_wxyz",
    "torque_vector",
]


class RobotError(FootholdsError, ValueError):
    """Misuse of a robot backend: unknown joint names, bad shapes, NaN torques."""


def _checked(owner: str, name: str, value: object, n: int) -> np.ndarray:
    """``value`` as a float64 array of shape (n,) (no finiteness check: the caller does it)."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise RobotError(f"{owner}.{name}: not an array of numbers ({exc})") from None
    if arr.shape != (n,):
        raise RobotError(f"{owner}.{name}: expected shape ({n},), got {arr.shape}")
    return arr


#: Layout of a sample's float buffer: the base fields in this order, then the
#: joint positions, joint velocities and (when reported) applied torques.
_BASE_FIELDS = (("base_position", 3), ("base_quat_wxyz", 4), ("base_linear_velocity", 3),
                ("base_angular_velocity", 3))
_BASE_SIZE = 13


@dataclass(frozen=True, eq=False)
class RobotSample:
    """One reading of the robot's state.

    Every array is a read-only float64 view into one buffer owned by the
    sample. The constructor validates its input (shapes, finiteness, a
    quaternion of norm near 1, unique joint names); a backend that builds
    the arrays itself can skip that with :meth:`trusted`.

    Parameters
    ----------
    time_s : float
        Robot time of the reading, seconds.
    base_position : (3,) array
        Floating-base origin in the world frame, m.
    base_quat_wxyz : (4,) array
        Base orientation, unit quaternion (w, x, y, z); normalised on construction.
    base_linear_velocity : (3,) array
        Base origin velocity in the world frame, m/s.
    base_angular_velocity : (3,) array
        Base angular velocity in the world frame, rad/s.
    joint_names : tuple of str
        Order of the joint arrays.
    joint_positions, joint_velocities : (n,) arrays
        rad and rad/s (m and m/s for prismatic joints), in ``joint_names`` order.
    contacts : mapping str -> bool
        Contact flag of each named contact point (``"left_toe"``, ...).
    applied_torques : (n,) array or None
        Torques the robot actually applied last (after limits and watchdog),
        when the backend reports them.
    """

    time_s: float
    base_position: np.ndarray
    base_quat_wxyz: np.ndarray
    base_linear_velocity: np.ndarray
    base_angular_velocity: np.ndarray
    joint_names: tuple[str, ...]
    joint_positions: np.ndarray
    joint_velocities: np.ndarray
    contacts: Mapping[str, bool] = field(default_factory=dict)
    applied_torques: np.ndarray | None = None

    def __post_init__(self) -> None:
        o = "RobotSample"
        try:
            t = float(self.time_s)
        except (TypeError, ValueError):
            raise RobotError(f"{o}.time_s: not a number: {self.time_s!r}") from None
        if not math.isfinite(t):
            raise RobotError(f"{o}.time_s: not finite")
        names = tuple(self.joint_names)
        if len(set(names)) != len(names):
            raise RobotError(f"{o}.joint_names: duplicate names")
        n = len(names)
        fields: list[tuple[str, int]] = [*_BASE_FIELDS, ("joint_positions", n),
                                         ("joint_velocities", n)]
        if self.applied_torques is not None:
            fields.append(("applied_torques", n))
        buf = np.empty(_BASE_SIZE + len(fields[4:]) * n)
        i = 0
        for name, size in fields:
            buf[i:i + size] = _checked(o, name, getattr(self, name), size)
            i += size
        if not np.isfinite(buf).all():
            bad = [name for name, size in fields
                   if not np.isfinite(np.asarray(getattr(self, name), dtype=np.float64)).all()]
            raise RobotError(f"{o}.{bad[0] if bad else 'arrays'}: contains NaN or inf")
        quat = buf[3:7]
        norm = math.sqrt(float(quat @ quat))
        if not 0.5 < norm < 2.0:
            raise RobotError(f"{o}.base_quat_wxyz: norm {norm} is not close to 1")
        quat /= norm
        contacts = {str(k): bool(v) for k, v in self.contacts.items()}
        self._fill(t, buf, names, contacts, self.applied_torques is not None,
                   {nm: j for j, nm in enumerate(names)})

    def _fill(self, time_s: float, buf: np.ndarray, names: tuple[str, ...],
              contacts: dict[str, bool], has_applied: bool, index: Mapping[str, int],
              rotation: np.ndarray | None = None) -> None:
        """Set every field as a read-only view of ``buf`` (layout of ``_BASE_FIELDS``)."""
        buf.setflags(write=False)
        if rotation is not None:
            rotation.setflags(write=False)
        n = len(names)
        # One update of the instance dict (a frozen dataclass refuses attribute assignment).
        self.__dict__.update(
            time_s=time_s, base_position=buf[0:3], base_quat_wxyz=buf[3:7],
            base_linear_velocity=buf[7:10], base_angular_velocity=buf[10:13],
            joint_names=names, joint_positions=buf[13:13 + n],
            joint_velocities=buf[13 + n:13 + 2 * n],
            applied_torques=buf[13 + 2 * n:13 + 3 * n] if has_applied else None,
            contacts=contacts, _index=index, _rotation=rotation)

    @classmethod
    def trusted(cls, time_s: float, buffer: np.ndarray, joint_names: tuple[str, ...],
                contacts: dict[str, bool], joint_index: Mapping[str, int],
                has_applied_torques: bool, rotation: np.ndarray | None = None
                ) -> RobotSample:
        """A sample from a buffer the backend built itself, without re-validation.

        For backends only (the simulator): external input goes through the
        validating constructor. The caller guarantees what that constructor
        would check.

        Parameters
        ----------
        time_s : float
            Robot time, s (finite).
        buffer : (13 + k n,) float64 array
            Finite values laid out as base position (3), unit quaternion
            (w, x, y, z) (4), base linear velocity (3), base angular velocity
            (3), joint positions (n), joint velocities (n) and, when
            ``has_applied_torques`` (``k = 3``, else ``k = 2``), applied
            torques (n). The sample takes it over and makes it read-only.
        joint_names : tuple of str
            ``n`` distinct names.
        contacts : dict str -> bool
            Not kept or modified by the caller afterwards.
        joint_index : mapping str -> int
            Position of each name in ``joint_names``; may be shared by many
            samples and is never modified.
        has_applied_torques : bool
        rotation : (3, 3) float64 array, optional
            :attr:`base_rotation` when the backend has it already: exactly what
            :func:`quat_wxyz_to_matrix` gives for the buffer's quaternion. The
            sample takes it over and makes it read-only. Computed on first use
            when not given.

        Raises
        ------
        RobotError
            If the buffer's shape does not match ``joint_names``.
        """
        n = len(joint_names)
        if buffer.shape != (_BASE_SIZE + (3 if has_applied_torques else 2) * n,):
            raise RobotError(f"RobotSample.trusted: buffer of shape {buffer.shape} does not "
                             f"match {n} joints")
        obj = cls.__new__(cls)
        if rotation is not None and rotation.shape != (3, 3):
            raise RobotError(f"RobotSample.trusted: rotation of shape {rotation.shape}")
        obj._fill(time_s, buffer, joint_names, contacts, has_applied_torques, joint_index,
                  rotation)
        return obj

    def _i(self, name: str) -> int:
        try:
            return self._index[name]  # type: ignore[attr-defined, no-any-return]
        except KeyError:
            raise RobotError(f"unknown joint {name!r}; known: {list(self.joint_names)}") from None

    def q(self, name: str) -> float:
        """Position of joint ``name``."""
        return float(self.joint_positions[self._i(name)])

    def qd(self, name: str) -> float:
        """Velocity of joint ``name``."""
        return float(self.joint_velocities[self._i(name)])

    def in_contact(self, name: str) -> bool:
        """Contact flag of contact point ``name`` (``False`` when not reported)."""
        return bool(self.contacts.get(name, False))

    @property
    def base_rotation(self) -> np.ndarray:
        """(3, 3) rotation world <- base (read-only; computed once per sample)."""
        r: np.ndarray | None = self._rotation  # type: ignore[attr-defined]
        if r is None:
            r = quat_wxyz_to_matrix(self.base_quat_wxyz)
            r.setflags(write=False)
            object.__setattr__(self, "_rotation", r)
        return r

    @property
    def base_pose(self) -> np.ndarray:
        """(4, 4) homogeneous ``T_world_base``."""
        t = np.eye(4)
        t[:3, :3] = self.base_rotation
        t[:3, 3] = self.base_position
        return t




def torque_vector(joint_names: Sequence[str], torques: Mapping[str, float]) -> np.ndarray:
    """Torques by name -> (n,) array in ``joint_names`` order; missing joints get 0.

    Raises
    ------
    RobotError
        On a name not in ``joint_names`` or a non-finite value.
    """
    if len(torques) == len(joint_names) and tuple(torques) == tuple(joint_names):
        # Every joint, in order (what a controller sends each tick): one conversion and
        # one finiteness check; anything unusual takes the per-name path below.
        try:
            fast = [float(v) for v in torques.values()]
        except (TypeError, ValueError):
            fast = None
        # a non-finite value makes the sum non-finite (so may large finite ones: the
        # per-name path below then accepts them)
        if fast is not None and math.isfinite(sum(fast)):
            return np.array(fast)
    index = {n: i for i, n in enumerate(joint_names)}
    out = np.zeros(len(joint_names))
    for name, value in torques.items():
        i = index.get(name)
        if i is None:
            raise RobotError(f"unknown joint {name!r}; known: {list(joint_names)}")
        v = float(value)
        if not math.isfinite(v):
            raise RobotError(f"torque for {name!r} is not finite: {value!r}")
        out[i] = v
    return out


class Robot(abc.ABC):
    """A robot the controller can read and command.

    Subclasses provide :attr:`joint_names`, :attr:`contact_names`,
    :meth:`read_state` and :meth:`send_torques`.
    """

    @property
    @abc.abstractmethod
    def joint_names(self) -> tuple[str, ...]:
        """Names of the actuated joints, in the order of the state arrays."""

    @property
    @abc.abstractmethod
    def contact_names(self) -> tuple[str, ...]:
        """Names of the contact points whose flags :meth:`read_state` reports."""

    @abc.abstractmethod
    def read_state(self) -> RobotSample:
        """The latest state reading."""

    @abc.abstractmethod
    def send_torques(self, torques: Mapping[str, float]) -> None:
        """Command joint torques by name, N m (joints not named get zero).

        Raises
        ------
        RobotError
            On unknown names or non-finite values.
        """

    def torque_limits(self) -> Mapping[str, float]:
        """Symmetric torque limit of each joint, N m (``inf`` when unknown)."""
        return {n: math.inf for n in self.joint_names}


class SimulatedRobot(Robot):
    """A robot whose time advances only when :meth:`step` is called.

    The controller loop calls :meth:`send_torques` then :meth:`step`;
    :attr:`time_step_s` is the physics step, and control periods must be
    exact multiples of it.
    """

    @property
    @abc.abstractmethod
    def time_step_s(self) -> float:
        """Physics step, s."""

    @property
    @abc.abstractmethod
    def step_count(self) -> int:
        """Number of physics steps taken since construction or reset."""

    @abc.abstractmethod
    def step(self, n: int = 1) -> None:
        """Advance the simulation ``n`` physics steps, holding the last torques."""

    def apply_base_impulse(self, impulse_ns: np.ndarray) -> None:
        """Apply a world-frame linear impulse (N s) to the base at its CoM, for push tests."""
        raise RobotError(f"{type(self).__name__} does not support pushes")
