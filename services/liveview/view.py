"""The live view's Foxglove channels, and how bus messages become what they show.

:class:`LiveView` takes decoded neurogaze messages (a tick's worth at a time) and logs display
messages on Foxglove channels; it knows nothing of Zenoh, so it runs against any Foxglove sink (the
WebSocket server of the service, or an MCAP file).

Topics (:data:`TOPICS`) and what a person plots from them:

=====================  =======================================  =======================================
topic                  schema                                   plot / panel
=====================  =======================================  =======================================
``/eeg/raw``           ``neurogaze.v1.EegBlock``                ``/eeg/raw.data_uv[0]`` ... (block means)
``/eeg/filtered``      ``neurogaze.v1.EegBlock``                eqs. (1)-(4) on every channel
``/features``          ``neurogaze.v1.Features``                ``/features.u[0]``: PCA inputs u_k (eq. 7)
``/position/decoded``  ``neurogaze.v1.DecodedPosition``         ``.x_m`` vs ``/position/actual.position_m[0]``
``/position/actual``   ``neurogaze.v1.TrackerBlock``            the tracker's Z_i (ground truth)
``/robot/target``      ``neurogaze.v1.RobotTarget``             Z_d of eq. (25)
``/robot/end_effector`` ``neurogaze.v1.EndEffectorState``       Z of eq. (25)
``/robot/joints``      ``foxglove.JointStates``                 joint angles
``/robot/scene``       ``foxglove.SceneUpdate``                 3D panel: the arm, its hand and target
``/eeg/info``          ``neurogaze.v1.StreamInfo``              channel names (also ``/tracker/info``)
``/robot/info``        ``neurogaze.v1.RobotInfo``               the arm the robot announces, its joints
=====================  =======================================  =======================================

The scene draws the arm set by :meth:`LiveView.set_arm` (a name of :mod:`shared.robot.arms`; the
PA-10 by default): a line through its base, joint origins and tool, from that arm's own kinematics.

The neurogaze topics carry the bus schemas themselves (protobuf, the FileDescriptorSet of
:mod:`shared.messages`), so Foxglove decodes them as it decodes our MCAP files.  Each display
message's log time is the acquisition time of the newest sample behind it: the plots share the
acquisition clock.  The acquisition's :class:`StreamInfo` messages are passed on as
``/<stream>/info`` (``/eeg/info``: the channel names behind ``data_uv[i]``).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import foxglove
import numpy as np
from foxglove.channels import JointStatesChannel, SceneUpdateChannel
from foxglove.messages import (
    Color,
    JointState,
    JointStates,
    LinePrimitive,
    Point3,
    Pose,
    Quaternion,
    SceneEntity,
    SceneUpdate,
    SpherePrimitive,
    Timestamp,
    Vector3,
)

from shared import messages
from services.liveview.display import BlockMean, EegDisplayFilter

__all__ = ["TOPICS", "LiveView"]

TOPICS = (
    "/eeg/raw",
    "/eeg/filtered",
    "/features",
    "/position/decoded",
    "/position/actual",
    "/robot/target",
    "/robot/end_effector",
    "/robot/joints",
    "/robot/scene",
)

_SCHEMA_DATA = messages.file_descriptor_set()


def _channel(topic: str, kind: type, context: foxglove.Context | None) -> foxglove.Channel:
    schema = foxglove.Schema(name=messages.full_name(kind), encoding="protobuf", data=_SCHEMA_DATA)
    return foxglove.Channel(topic, schema=schema, message_encoding="protobuf", context=context)


def _stamp(ns: int) -> Timestamp:
    return Timestamp(sec=ns // 1_000_000_000, nsec=ns % 1_000_000_000)


class _Decimated:
    """Block means of one sample stream over runs ``[j f, (j + 1) f)`` of the sample index, restarted
    after a gap (a run never spans one)."""

    def __init__(self, factor: int) -> None:
        self.factor = factor
        self.mean: BlockMean | None = None
        self.next_index = -1

    def feed(self, index: np.ndarray, times: np.ndarray, X: np.ndarray) -> list[tuple[int, int, np.ndarray]]:
        """(sample index, acquisition time, mean) of each run the rows complete."""
        if self.mean is None or self.mean.n_channels != X.shape[1]:
            self.mean = BlockMean(X.shape[1], self.factor)
        out: list[tuple[int, int, np.ndarray]] = []
        # Split where the index jumps (a ring dropped samples, or the source restarted).
        breaks = np.flatnonzero(np.diff(index) != 1) + 1
        start = 0
        for stop in [*breaks.tolist(), index.size]:
            if index[start] != self.next_index:
                self.mean.reset()
            first = start
            if self.mean.pending == 0:
                # Runs start on multiples of the factor: every decimated stream then shows points at
                # the same sample indices (decoded vs. actual position compare point for point).
                first = start + int(-index[start] % self.factor)
            if first < stop:
                ends, means = self.mean.process(X[first:stop])
                out.extend((int(index[first + e]), int(times[first + e]), m) for e, m in zip(ends, means))
            self.next_index = int(index[stop - 1]) + 1
            start = stop
        return out


def _rows(msgs: Sequence[Any]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sample indices, acquisition times and values (n, K) of a list of sample blocks (those with the
    newest message's channel count: a montage change within a tick keeps the new montage)."""
    idx, times, blocks = [], [], []
    n_channels = msgs[-1].n_channels
    for msg in msgs:
        if msg.n_channels != n_channels:
            continue
        block = messages.block_array(msg)
        n = block.shape[0]
        idx.append(msg.header.sample_index + np.arange(n))
        times.append(np.full(n, msg.header.acq_time_ns, dtype=np.int64))
        blocks.append(block)
    return np.concatenate(idx), np.concatenate(times), np.vstack(blocks)


class LiveView:
    """Turns bus messages into decimated display messages on Foxglove channels.

    Parameters
    ----------
    factor : int
        Samples per displayed point for the 500 Hz streams (10: 50 points a second).
    context : foxglove.Context, optional
        Where the channels are created (the global context, which the WebSocket server of
        ``foxglove.start_server`` serves, if None).
    kinematics : object, optional
        A :class:`shared.robot.model.Kinematics` for the arm in the 3D scene (built on first use from
        ``arm``).
    arm : str
        The registered arm drawn in the 3D scene (``pa10`` by default; :meth:`set_arm` changes it).

    Notes
    -----
    Not thread-safe: one display loop calls it.  Every method takes what a tick drained, in order.
    """

    def __init__(self, factor: int = 10, context: foxglove.Context | None = None, kinematics: Any = None,
                 arm: str = "pa10") -> None:
        if factor < 1:
            raise ValueError(f"decimation factor must be at least 1, got {factor}")
        self.factor = int(factor)
        self._context = context
        self.eeg_raw = _channel("/eeg/raw", messages.EegBlock, context)
        self.eeg_filtered = _channel("/eeg/filtered", messages.EegBlock, context)
        self.features_ch = _channel("/features", messages.Features, context)
        self.decoded_ch = _channel("/position/decoded", messages.DecodedPosition, context)
        self.actual_ch = _channel("/position/actual", messages.TrackerBlock, context)
        self.target_ch = _channel("/robot/target", messages.RobotTarget, context)
        self.ee_ch = _channel("/robot/end_effector", messages.EndEffectorState, context)
        self.joints_ch = JointStatesChannel("/robot/joints", context=context)
        self.scene_ch = SceneUpdateChannel("/robot/scene", context=context)
        self._channels: dict[str, Any] = {
            "/eeg/raw": self.eeg_raw, "/eeg/filtered": self.eeg_filtered, "/features": self.features_ch,
            "/position/decoded": self.decoded_ch, "/position/actual": self.actual_ch, "/robot/target": self.target_ch,
            "/robot/end_effector": self.ee_ch, "/robot/joints": self.joints_ch, "/robot/scene": self.scene_ch,
        }
        self._raw, self._filtered, self._features = _Decimated(factor), _Decimated(factor), _Decimated(factor)
        self._decoded, self._actual = _Decimated(factor), _Decimated(factor)
        self._filter: EegDisplayFilter | None = None
        self._filter_next = -1
        self._kinematics = kinematics
        self.arm = arm
        self._joint_names: list[str] | None = None
        self._target: np.ndarray | None = None
        self._ee: np.ndarray | None = None
        self._info: dict[str, foxglove.Channel] = {}
        self.logged = 0

    def watched(self, topics: Sequence[str]) -> bool:
        """Whether any sink (a Foxglove client's subscription, a recording) takes one of ``topics``."""
        return any(self._channels[t].has_sinks() for t in topics)

    # --- sample streams (every message of the tick, in order) -------------------------------------

    def eeg(self, msgs: Sequence[Any]) -> None:
        """Raw EEG blocks: block means on ``/eeg/raw``, eqs. (1)-(4) then block means on ``/eeg/filtered``."""
        if not msgs:
            return
        index, times, X = _rows(msgs)
        for k, t, m in self._raw.feed(index, times, X):
            self._log_block(self.eeg_raw, messages.EegBlock, m, k, t)
        if X.shape[1] < 2:
            return
        if self._filter is None or self._filter.n_channels != X.shape[1] or index[0] != self._filter_next:
            self._filter = EegDisplayFilter(X.shape[1])  # a gap or a new montage: start the filter again
        W = self._filter.process(X)
        self._filter_next = int(index[-1]) + 1
        for k, t, m in self._filtered.feed(index, times, W):
            self._log_block(self.eeg_filtered, messages.EegBlock, m, k, t)

    def features(self, msgs: Sequence[Any]) -> None:
        """Features: block means of u_k (and of y_k while calibrating) on ``/features``."""
        if not msgs:
            return
        m = msgs[-1].n_inputs
        msgs = [msg for msg in msgs if msg.n_inputs == m]  # a hot-swap changed m within the tick: the newest m
        with_y = all(msg.n_outputs == msgs[-1].n_outputs > 0 for msg in msgs)
        rows_u, rows_y, idx, times = [], [], [], []
        for msg in msgs:
            u, y = messages.features_arrays(msg)
            rows_u.append(u)
            rows_y.append(y if with_y else np.zeros((u.shape[0], 0)))
            idx.append(msg.header.sample_index + np.arange(u.shape[0]))
            times.append(np.full(u.shape[0], msg.header.acq_time_ns, dtype=np.int64))
        U, Y = np.vstack(rows_u), np.vstack(rows_y)
        for k, t, mean in self._features.feed(np.concatenate(idx), np.concatenate(times), np.hstack([U, Y])):
            out = messages.features_message(mean[None, :m], mean[None, m:] if Y.shape[1] else None,
                                            sample_index=k, acq_time_ns=t)
            out.model_version = msgs[-1].model_version
            self._log(self.features_ch, out, t)

    def decoded(self, msgs: Sequence[Any]) -> None:
        """Decoded positions: block means on ``/position/decoded``."""
        if not msgs:
            return
        idx = np.array([m.header.sample_index for m in msgs])
        times = np.array([m.header.acq_time_ns for m in msgs], dtype=np.int64)
        Z = np.array([[m.x_m, m.y_m, m.z_m] for m in msgs])
        for k, t, z in self._decoded.feed(idx, times, Z):
            out = messages.DecodedPosition(x_m=float(z[0]), y_m=float(z[1]), z_m=float(z[2]),
                                           model_version=msgs[-1].model_version)
            out.header.sample_index, out.header.acq_time_ns = k, t
            self._log(self.decoded_ch, out, t)

    def actual(self, msgs: Sequence[Any]) -> None:
        """Tracker blocks (the ground truth Z_i): block means on ``/position/actual``."""
        if not msgs:
            return
        index, times, X = _rows(msgs)
        for k, t, m in self._actual.feed(index, times, X):
            self._log_block(self.actual_ch, messages.TrackerBlock, m, k, t)

    # --- the robot (newest only) ------------------------------------------------------------------

    def robot(self, joint_state: Any | None, end_effector: Any | None, target: Any | None) -> None:
        """The newest robot messages of the tick: ``/robot/target``, ``/robot/end_effector``,
        ``/robot/joints`` and the 3D scene ``/robot/scene``."""
        if target is not None:
            self._target = np.array([target.x_m, target.y_m, target.z_m])
            self._log(self.target_ch, target, target.header.acq_time_ns or None)
        if end_effector is not None:
            self._ee = np.array([end_effector.x_m, end_effector.y_m, end_effector.z_m])
            self._log(self.ee_ch, end_effector, end_effector.header.acq_time_ns or None)
        if joint_state is None:
            return
        q = np.fromiter(joint_state.position_rad, dtype=np.float64)
        when = joint_state.header.acq_time_ns or None
        names = self._names(q.size)
        velocity = list(joint_state.velocity_rad_s) or [0.0] * q.size
        stamp = _stamp(when) if when else None
        self.joints_ch.log(JointStates(timestamp=stamp, joints=[
            JointState(name=n, position=float(p), velocity=float(v)) for n, p, v in zip(names, q, velocity)]),
            log_time=when)
        self.logged += 1
        points = self._arm_points(q)
        if points is None:
            return
        self.scene_ch.log(self._scene(points, stamp), log_time=when)
        self.logged += 1

    def set_arm(self, name: str) -> None:
        """Draw the registered arm ``name`` from now on (ValueError for an unknown name)."""
        from shared.robot.names import ARM_NAMES

        if name not in ARM_NAMES:
            raise ValueError(f"arm: expected one of {', '.join(ARM_NAMES)}, got {name!r}")
        if name != self.arm:
            self.arm = name
            self._kinematics = None  # built from the new arm on the next joint state
            self._joint_names = None

    def robot_info(self, msg: Any) -> None:
        """The robot's :class:`RobotInfo` on ``/robot/info`` (which arm the scene's joints belong to)."""
        channel = self._info.get("robot")
        if channel is None:
            channel = self._info["robot"] = _channel("/robot/info", messages.RobotInfo, self._context)
        self._log(channel, msg, msg.header.acq_time_ns or None)

    def _names(self, n: int) -> list[str]:
        if self._joint_names is None or len(self._joint_names) != n:
            kin = self._kin()
            if kin is not None and kin.nq == n:
                self._joint_names = [kin.model.names[i] for i in range(1, kin.model.njoints)]
            else:
                self._joint_names = [f"joint{i + 1}" for i in range(n)]
        return self._joint_names

    def _kin(self) -> Any:
        if self._kinematics is None:
            from shared.robot.arms import get_arm  # MuJoCo and Pinocchio: loaded once, on the first joint state

            self._kinematics = get_arm(self.arm).kinematics()
        return self._kinematics

    def _arm_points(self, q: np.ndarray) -> np.ndarray | None:
        kin = self._kin()
        if q.shape != (kin.nq,) or not np.all(np.isfinite(q)):
            return None
        joints = kin.joint_positions(q)
        hand = kin.forward_kinematics(q)
        return np.vstack([np.zeros(3), joints, hand])

    def _scene(self, points: np.ndarray, stamp: Timestamp | None) -> SceneUpdate:
        identity = Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)

        def sphere(p: np.ndarray, size: float, color: Color) -> SpherePrimitive:
            return SpherePrimitive(pose=Pose(position=Vector3(x=float(p[0]), y=float(p[1]), z=float(p[2])),
                                             orientation=identity),
                                   size=Vector3(x=size, y=size, z=size), color=color)

        spheres = [sphere(points[-1], 0.05, Color(r=0.1, g=0.5, b=1.0, a=1.0))]
        if self._target is not None:
            spheres.append(sphere(self._target, 0.04, Color(r=1.0, g=0.3, b=0.1, a=0.8)))
        arm = LinePrimitive(pose=Pose(position=Vector3(x=0.0, y=0.0, z=0.0), orientation=identity),
                            thickness=0.04, points=[Point3(x=float(p[0]), y=float(p[1]), z=float(p[2])) for p in points],
                            color=Color(r=0.8, g=0.8, b=0.8, a=1.0))
        entity = SceneEntity(timestamp=stamp, frame_id="base", id=self.arm, lines=[arm], spheres=spheres)
        return SceneUpdate(entities=[entity])

    # --- logging ----------------------------------------------------------------------------------

    def _log_block(self, channel: foxglove.Channel, kind: type, values: np.ndarray, index: int, when: int) -> None:
        self._log(channel, messages.sample_block(kind, values[None, :], sample_index=index, acq_time_ns=when), when)

    def _log(self, channel: foxglove.Channel, msg: Any, when: int | None) -> None:
        channel.log(messages.encode(msg), log_time=when)
        self.logged += 1

    def info(self, msg: Any) -> None:
        """A :class:`StreamInfo` (channel names, unit, rate) on ``/eeg/info``, ``/tracker/info``...:
        what the plots' channel indices mean."""
        channel = self._info.get(msg.stream)
        if channel is None:
            channel = self._info[msg.stream] = _channel(f"/{msg.stream}/info", messages.StreamInfo, self._context)
        self._log(channel, msg, msg.header.acq_time_ns or None)
