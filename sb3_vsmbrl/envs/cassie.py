"""``CassieWalk-v0``: the Agility Cassie biped of MuJoCo Menagerie walking forward at a commanded speed.

The setup follows the paper's second experiment (after Xie et al.): MuJoCo steps at 0.5 ms and a PD loop on the
ten motors runs at every one of those steps (2 kHz); every 30 ms (60 steps) the policy sets new PD targets, as
offsets from a nominal standing pose added to an optional expert's offsets. Everything is documented in
``docs/cassie.md``; the constants below are the single source of the numbers quoted there.

**Model.** ``scene.xml`` of Menagerie's ``agility_cassie`` (MIT licensed), found by :func:`find_cassie_model`
under ``$MENAGERIE_ROOT`` or through the ``mujoco-menagerie`` package, which downloads it once. It is not copied
into this project. Two edits are made on the parsed model, nothing else changes:

* the ten ``motor`` actuators become joint-side PD servos (gear 1, force ``kp (target - q) - kd dq`` clamped to
  :data:`TORQUE_LIMITS`), so MuJoCo evaluates the PD law inside every ``mj_step``;
* twelve inert ``controller-*`` slide joints (one body each, no geom) hold the controller's memory (gait phase,
  command, last action) as MuJoCo state, so ``qpos``/``qvel`` are the env's whole state: the exact-simulator
  on-board model rebuilds it from an observation with :func:`decode_observation` (registered here with
  :func:`sb3_vsmbrl.envs.decoders.register_decoder`).
  The joints have no force on them (gravity is normal to their axis, no damping, no contacts), so MuJoCo leaves
  them where the env writes them.

**Observation** (float64, :data:`OBS_DIM` = 78): pelvis height (1), pelvis orientation quaternion w, x, y, z (4),
pelvis linear velocity in the world frame (3), pelvis angular velocity in the pelvis frame (3) (the free joint's
``qvel``), positions of all 22 robot joints (28: the two Achilles-rod ball joints are quaternions), their
velocities (26), gait clock ``sin(2 pi phase), cos(2 pi phase)`` (2), commanded forward speed (1), the previous
action (10). Only the pelvis x and y are left out: the floor is an infinite plane, so they change nothing.

**Action** (10, in [-1, 1]): PD targets ``clip(NOMINAL_POSE + ACTION_SCALE * (action + expert(obs)), joint range)``
for the motors in :data:`MOTOR_JOINTS` order.

**Reward**: ``W_SPEED * speed + W_UPRIGHT * upright + W_GAIT * gait - W_ACTION_RATE * action_rate -
W_TORQUE * torque``, each weighted term in ``info`` as ``reward_<term>`` (they sum to the reward):

* ``speed = exp(-((vx - command)^2 + vy^2) / SPEED_SIGMA^2)``, velocities averaged over the 30 ms step;
* ``upright = exp(-tilt^2 / TILT_SIGMA^2)``, tilt = angle between the pelvis z axis and the vertical;
* ``gait``: per foot, its stance weight times ``exp(-(foot speed / FOOT_SPEED_SIGMA)^2)`` plus its swing weight
  times ``exp(-(foot normal force / body weight / FOOT_FORCE_SIGMA)^2)``, averaged over both feet. The left foot's
  stance weight is ``(1 + tanh(sin(2 pi phase) / GAIT_BLEND)) / 2``, the right foot's is one minus that, so the
  clock asks the feet to alternate once per :data:`GAIT_PERIOD`;
* ``action_rate = mean((action - previous action)^2)``;
* ``torque = mean((tau / TORQUE_LIMITS)^2)`` over the motors and all 60 sim steps.

**Episode**: starts from the settled nominal stance (see :func:`standing_qpos`) with uniform velocity noise of
``reset_noise_scale`` and a command drawn uniformly from ``command_range``; terminates when the pelvis is below
:data:`MIN_PELVIS_HEIGHT` (or MuJoCo reports a numerical instability); ``gym.make`` truncates it after
:data:`TIME_LIMIT` seconds (:data:`MAX_EPISODE_STEPS` = 300 steps, the registered ``max_episode_steps``; the env
itself never truncates, as Gymnasium's MuJoCo envs, so ``gym.make(..., max_episode_steps=n)`` changes it).
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path
from typing import Any, cast

import mujoco
import numpy as np
import torch as th
from gymnasium import spaces, utils
from gymnasium.envs.mujoco.mujoco_env import MujocoEnv
from numpy.typing import NDArray

from sb3_vsmbrl.envs.decoders import register_decoder
from sb3_vsmbrl.envs.termination import register_termination_fn

__all__ = [
    "ACTION_SCALE",
    "CASSIE_ENV_ID",
    "CONTROL_DT",
    "GAIT_PERIOD",
    "KD",
    "KP",
    "MAX_EPISODE_STEPS",
    "MIN_PELVIS_HEIGHT",
    "MOTOR_JOINTS",
    "NOMINAL_POSE",
    "OBS_DIM",
    "SIM_STEPS_PER_ACTION",
    "SIM_TIMESTEP",
    "TIME_LIMIT",
    "TORQUE_LIMITS",
    "CassieModelNotFoundError",
    "CassieWalkEnv",
    "cassie_walk_termination",
    "decode_observation",
    "find_cassie_model",
    "standing_qpos",
]

CASSIE_ENV_ID = "CassieWalk-v0"
MENAGERIE_ROBOT = "agility_cassie"
MENAGERIE_SCENE = "scene.xml"  # the robot plus a floor plane and lights

# ---------------------------------------------------------------------------------------------------- timing
SIM_TIMESTEP = 0.0005  # s, MuJoCo step; the Menagerie model's own <option timestep>, checked at load
SIM_STEPS_PER_ACTION = 60  # PD targets are held for 60 sim steps
CONTROL_DT = SIM_TIMESTEP * SIM_STEPS_PER_ACTION  # 0.03 s between actions

# ------------------------------------------------------------------------------------------------ PD control
MOTOR_JOINTS = (
    "left-hip-roll",
    "left-hip-yaw",
    "left-hip-pitch",
    "left-knee",
    "left-foot",
    "right-hip-roll",
    "right-hip-yaw",
    "right-hip-pitch",
    "right-knee",
    "right-foot",
)
# Joint-side gains (N m / rad, N m s / rad) per leg: roll, yaw, pitch, knee, foot. The knee and foot are stiffer
# than the gains usually quoted for walking because the leg springs make Cassie on fixed targets an inverted
# pendulum on soft joints: with those gains the closed loop at the balanced stance has unstable modes and Cassie
# falls; with these it has none and the nominal stance holds (docs/cassie.md, "Why these gains", has the eigenvalues
# and the check).
KP = np.array([400.0, 300.0, 400.0, 1500.0, 600.0] * 2)
KD = np.array([20.0, 15.0, 10.0, 25.0, 8.0] * 2)
# Joint torque limits (N m): the Menagerie motors' ctrlrange times their gear (4.5 x 25, 12.2 x 16, 0.9 x 50).
TORQUE_LIMITS = np.array([112.5, 112.5, 195.2, 195.2, 45.0] * 2)
# Nominal standing targets (rad): the Menagerie "home" keyframe's motor angles with the hips abducted by 0.15 rad
# (feet 0.5 m apart, which makes the roll mode stable) and hip pitch / foot trimmed (-0.0045 / -0.0562 rad) so the
# settled stance needs no external force to balance.
NOMINAL_POSE = np.array([0.15, 0.0, 0.4928, -1.1997, -1.6530, -0.15, 0.0, 0.4928, -1.1997, -1.6530])
# Target offset per unit of action (rad): roll and yaw move less, they carry the body's weight sideways.
ACTION_SCALE = np.array([0.15, 0.15, 0.5, 0.5, 0.5] * 2)

# ------------------------------------------------------------------------------------------------------ task
GAIT_PERIOD = 0.8  # s, one full left-right stepping cycle of the clock
GAIT_BLEND = 0.2  # width of the smooth stance/swing switch, in units of sin(2 pi phase)
COMMAND_RANGE = (0.0, 1.0)  # m/s, forward speed drawn at reset
MIN_PELVIS_HEIGHT = 0.6  # m; the settled stance holds the pelvis at about 0.95 m
TIME_LIMIT = 9.0  # s, applied by the registration's TimeLimit wrapper
MAX_EPISODE_STEPS = round(TIME_LIMIT / CONTROL_DT)  # 300, the registration's max_episode_steps (sb3_vsmbrl/envs)
RESET_NOISE_SCALE = 0.02  # half-width of the uniform noise on every robot velocity at reset (m/s, rad/s)
SETTLE_TIME = 4.0  # s of simulation that brings the "home" keyframe to rest on the nominal targets

W_SPEED, W_UPRIGHT, W_GAIT = 0.4, 0.3, 0.3  # positive terms, each in [0, 1]: the reward is at most 1
W_ACTION_RATE, W_TORQUE = 0.05, 0.05  # small penalties
SPEED_SIGMA = 0.3  # m/s
TILT_SIGMA = 0.2  # rad
FOOT_SPEED_SIGMA = 0.3  # m/s
FOOT_FORCE_SIGMA = 0.3  # in units of the robot's weight

# ------------------------------------------------------------------------------------------ state and layout
ROBOT_NQ, ROBOT_NV = 35, 32  # the Menagerie Cassie: free joint, 2 x (5 motor + 7 passive, 2 of them ball) joints
NUM_MOTORS = len(MOTOR_JOINTS)
_REGISTERS = ("phase", "command", *(f"last-action-{i}" for i in range(NUM_MOTORS)))
PHASE_QPOS, COMMAND_QPOS = ROBOT_NQ, ROBOT_NQ + 1
LAST_ACTION_QPOS = slice(ROBOT_NQ + 2, ROBOT_NQ + 2 + NUM_MOTORS)
NQ, NV = ROBOT_NQ + len(_REGISTERS), ROBOT_NV + len(_REGISTERS)

OBS_HEIGHT_QUAT = slice(0, 5)  # qpos[2:7]
OBS_PELVIS_VEL = slice(5, 11)  # qvel[0:6]
OBS_JOINT_POS = slice(11, 39)  # qpos[7:35]
OBS_JOINT_VEL = slice(39, 65)  # qvel[6:32]
OBS_CLOCK = slice(65, 67)
OBS_COMMAND = 67
OBS_LAST_ACTION = slice(68, 78)
OBS_DIM = 78

_UNSTABLE = (mujoco.mjtWarning.mjWARN_BADQPOS, mujoco.mjtWarning.mjWARN_BADQVEL, mujoco.mjtWarning.mjWARN_BADQACC)

#: An expert as the env calls it: observation (OBS_DIM,) -> action offsets (NUM_MOTORS,), in action units.
Expert = Callable[[NDArray[np.float64]], Any]


# ------------------------------------------------------------------------------------------------- the model
class CassieModelNotFoundError(FileNotFoundError):
    """The Menagerie Cassie model is neither under ``$MENAGERIE_ROOT`` nor obtainable through ``mujoco-menagerie``."""


_HOW_TO_GET_IT = (
    "CassieWalk-v0 needs the Agility Cassie model of MuJoCo Menagerie (MIT licensed; it is not shipped with "
    "sb3-vsmbrl). Either\n"
    "  * install the loader: pip install mujoco-menagerie  (or: pip install 'sb3-vsmbrl[cassie]'); it downloads "
    "the model (about 1 MB) on first use, or ahead of time with: mujoco-menagerie prefetch agility_cassie\n"
    "  * or, without internet: put a checkout of https://github.com/google-deepmind/mujoco_menagerie somewhere "
    "and set MENAGERIE_ROOT to the directory that holds agility_cassie/ (e.g. export MENAGERIE_ROOT=~/mujoco_menagerie)"
)


def find_cassie_model() -> Path:
    """Path of Menagerie's ``agility_cassie/scene.xml``.

    ``$MENAGERIE_ROOT`` is looked at first, here and not only inside the package, so a local tree works without
    ``mujoco-menagerie`` installed. Without it, ``mujoco_menagerie.get("agility_cassie").xml("scene")`` resolves
    the package's cache and downloads the model there if it is missing.

    :raises CassieModelNotFoundError: with instructions, if neither way finds it
    """
    root = os.environ.get("MENAGERIE_ROOT")
    if root:
        path = Path(root).expanduser() / MENAGERIE_ROBOT / MENAGERIE_SCENE
        if path.is_file():
            return path
        # The package would not look elsewhere either when MENAGERIE_ROOT is set: stop here with the reason.
        raise CassieModelNotFoundError(f"{path} does not exist (MENAGERIE_ROOT={root}).\n{_HOW_TO_GET_IT}")
    try:
        import mujoco_menagerie
    except ImportError:
        raise CassieModelNotFoundError(f"the package mujoco-menagerie is not installed.\n{_HOW_TO_GET_IT}") from None
    try:
        return Path(mujoco_menagerie.get(MENAGERIE_ROBOT).xml(MENAGERIE_SCENE.removesuffix(".xml")))
    except (mujoco_menagerie.MenagerieError, OSError) as error:
        raise CassieModelNotFoundError(f"mujoco-menagerie could not provide it: {error}\n{_HOW_TO_GET_IT}") from error


def build_cassie_model(xml_path: str | os.PathLike[str]) -> mujoco.MjModel:
    """Compile the Menagerie scene with the two edits described in the module docstring."""
    spec = mujoco.MjSpec.from_file(str(xml_path))
    actuators = {actuator.target: actuator for actuator in spec.actuators}
    if set(actuators) != set(MOTOR_JOINTS):
        raise ValueError(f"{xml_path}: expected motors on {MOTOR_JOINTS}, found {sorted(actuators)}")
    for name, kp, kd, tau in zip(MOTOR_JOINTS, KP, KD, TORQUE_LIMITS, strict=True):
        actuator = actuators[name]
        actuator.gear[:] = [1.0, 0.0, 0.0, 0.0, 0.0, 0.0]  # joint side: ctrl is the target angle in rad
        actuator.gaintype = mujoco.mjtGain.mjGAIN_FIXED
        actuator.gainprm[:3] = [kp, 0.0, 0.0]
        actuator.biastype = mujoco.mjtBias.mjBIAS_AFFINE
        actuator.biasprm[:3] = [0.0, -kp, -kd]  # force = kp * ctrl - kp * q - kd * dq
        actuator.forcerange[:] = [-tau, tau]
        actuator.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
    # The keyframe has the robot's 35 qpos only; the settled stance replaces it (standing_qpos).
    for key in list(spec.keys):
        spec.delete(key)
    for name in _REGISTERS:
        # One body per register (MuJoCo allows 6 dofs a body); x is normal to gravity, so nothing pushes them.
        body = spec.worldbody.add_body(name=f"controller-{name}", mass=1.0, inertia=[1.0, 1.0, 1.0])
        body.add_joint(name=f"controller-{name}", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[1.0, 0.0, 0.0])
    model = spec.compile()
    if model.nq != NQ or model.nv != NV or not np.isclose(model.opt.timestep, SIM_TIMESTEP):
        raise ValueError(
            f"{xml_path}: expected the Menagerie Cassie (nq={ROBOT_NQ}, nv={ROBOT_NV}, timestep={SIM_TIMESTEP}), got "
            f"nq={model.nq - len(_REGISTERS)}, nv={model.nv - len(_REGISTERS)}, timestep={model.opt.timestep}"
        )
    # Targets are limited to the joint's range, read after compiling: the XML gives ranges in degrees.
    model.actuator_ctrlrange[:] = model.jnt_range[model.actuator_trnid[:, 0]]
    model.actuator_ctrllimited[:] = 1
    return model


_STANDING: dict[str, NDArray[np.float64]] = {}


def standing_qpos(xml_path: str | os.PathLike[str], model: mujoco.MjModel | None = None) -> NDArray[np.float64]:
    """The nominal stance at rest: (NQ,) qpos, computed once per model file and cached.

    Menagerie's "home" keyframe has the springs unloaded; holding :data:`NOMINAL_POSE` for :data:`SETTLE_TIME`
    seconds lets them take the weight, so an episode starts at rest instead of with a 3 cm drop. The pelvis x and y
    are then set to 0 and the controller registers to 0.
    """
    key = str(Path(xml_path).resolve())
    if key not in _STANDING:
        model = model if model is not None else build_cassie_model(xml_path)
        home = mujoco.MjSpec.from_file(str(xml_path)).key("home")
        data = mujoco.MjData(model)
        data.qpos[:ROBOT_NQ] = home.qpos
        data.ctrl[:] = NOMINAL_POSE
        mujoco.mj_step(model, data, nstep=round(SETTLE_TIME / SIM_TIMESTEP))
        qpos = data.qpos.copy()
        qpos[:2] = 0.0
        qpos[ROBOT_NQ:] = 0.0
        _STANDING[key] = qpos
    return _STANDING[key].copy()


# ------------------------------------------------------------------------------------------------ the expert
def _as_expert(expert: Any) -> Expert | None:
    """The ``expert`` argument as the env calls it: a model or policy through its deterministic ``predict``."""
    if expert is None:
        return None
    if callable(getattr(expert, "predict", None)):
        model = expert

        def predict(obs: NDArray[np.float64]) -> Any:
            return model.predict(obs, deterministic=True)[0]

        return predict
    if callable(expert):
        return cast(Expert, expert)
    raise ValueError(
        f"expert={expert!r}: pass a callable obs -> action, or a loaded SB3 model or policy; load a saved one with "
        "sb3_vsmbrl.experts.load_expert(path, algo)"
    )


# --------------------------------------------------------------------------------------------------- the env
class CassieWalkEnv(MujocoEnv, utils.EzPickle):
    """Cassie walking forward at a commanded speed with 2 kHz PD control and 30 ms actions (module docstring).

    :param expert: None (targets are the nominal pose plus the action), a callable ``obs -> action`` whose output
        (in action units) is added to the agent's action before the PD controller, or a loaded SB3 model or policy
        (anything with ``predict``), used as ``expert.predict(obs, deterministic=True)[0]``. A model saved on disk:
        ``sb3_vsmbrl.experts.load_expert(path, algo)`` (the envs import no algorithm)
    :param command_range: (low, high) forward speed in m/s, drawn uniformly at each reset; equal bounds fix it
    :param reset_noise_scale: half-width of the uniform noise added to every robot velocity at reset
    :param model_path: a Menagerie-compatible ``scene.xml``; default: :func:`find_cassie_model`
    :param render_mode: None, "human", "rgb_array" or "depth_array" (Gymnasium's MuJoCo renderer)
    :param width: render width in pixels
    :param height: render height in pixels
    """

    metadata = {"render_modes": ["human", "rgb_array", "depth_array"], "render_fps": round(1.0 / CONTROL_DT)}

    def __init__(
        self,
        expert: Expert | Any = None,
        command_range: tuple[float, float] = COMMAND_RANGE,
        reset_noise_scale: float = RESET_NOISE_SCALE,
        model_path: str | os.PathLike[str] | None = None,
        render_mode: str | None = None,
        width: int = 480,
        height: int = 480,
    ) -> None:
        utils.EzPickle.__init__(
            self,
            expert=expert,
            command_range=command_range,
            reset_noise_scale=reset_noise_scale,
            model_path=model_path,
            render_mode=render_mode,
            width=width,
            height=height,
        )
        self._expert = _as_expert(expert)
        low, high = float(command_range[0]), float(command_range[1])
        if low > high:
            raise ValueError(f"command_range={command_range}: low > high")
        self.command_range = (low, high)
        self.reset_noise_scale = float(reset_noise_scale)
        path = Path(model_path).expanduser() if model_path is not None else find_cassie_model()
        observation_space = spaces.Box(-np.inf, np.inf, shape=(OBS_DIM,), dtype=np.float64)
        MujocoEnv.__init__(
            self,
            str(path.resolve()),
            SIM_STEPS_PER_ACTION,
            observation_space=observation_space,
            render_mode=render_mode,
            width=width,
            height=height,
            default_camera_config={"trackbodyid": 1, "distance": 3.0, "elevation": -15.0, "azimuth": 150.0},
        )
        ranges = np.array([self.model.joint(name).range for name in MOTOR_JOINTS])  # (10, 2)
        self._target_low, self._target_high = ranges[:, 0], ranges[:, 1]
        self._feet = [self.model.body(name).id for name in ("left-foot", "right-foot")]
        self._foot_geoms = [set(np.flatnonzero(self.model.geom_bodyid == foot)) for foot in self._feet]
        self._weight = float(self.model.body_subtreemass[self.model.body("cassie-pelvis").id] * -self.model.opt.gravity[2])
        self._init_qpos = standing_qpos(path, self.model)

    # MujocoEnv hooks --------------------------------------------------------------------------------------
    def _initialize_simulation(self) -> tuple[mujoco.MjModel, mujoco.MjData]:
        model = build_cassie_model(self.fullpath)
        # Only grow the offscreen buffer (as MujocoEnv does), so rgb_array frames can be as large as asked.
        model.vis.global_.offwidth = max(model.vis.global_.offwidth, self.width)
        model.vis.global_.offheight = max(model.vis.global_.offheight, self.height)
        return model, mujoco.MjData(model)

    def _set_action_space(self) -> spaces.Box:
        self.action_space = spaces.Box(-1.0, 1.0, shape=(NUM_MOTORS,), dtype=np.float32)
        return self.action_space

    def reset_model(self) -> NDArray[np.float64]:
        qpos = self._init_qpos.copy()
        qvel = np.zeros(self.model.nv)
        qvel[:ROBOT_NV] = self.np_random.uniform(-self.reset_noise_scale, self.reset_noise_scale, ROBOT_NV)
        qpos[COMMAND_QPOS] = self.np_random.uniform(*self.command_range)
        self.set_state(qpos, qvel)
        return self._get_obs()

    def _get_reset_info(self) -> dict[str, float]:
        return {"command": float(self.data.qpos[COMMAND_QPOS]), "phase": float(self.data.qpos[PHASE_QPOS])}

    # the env --------------------------------------------------------------------------------------------
    @property
    def command(self) -> float:
        """The commanded forward speed of this episode (m/s)."""
        return float(self.data.qpos[COMMAND_QPOS])

    @property
    def phase(self) -> float:
        """The gait clock's phase in [0, 1)."""
        return float(self.data.qpos[PHASE_QPOS])

    def _get_obs(self) -> NDArray[np.float64]:
        qpos, qvel = self.data.qpos, self.data.qvel
        angle = 2.0 * np.pi * qpos[PHASE_QPOS]
        return np.concatenate(
            [
                qpos[2:7],  # height, quaternion
                qvel[0:6],  # pelvis linear (world) and angular (pelvis frame) velocity
                qpos[7:ROBOT_NQ],
                qvel[6:ROBOT_NV],
                [np.sin(angle), np.cos(angle), qpos[COMMAND_QPOS]],
                qpos[LAST_ACTION_QPOS],
            ]
        )

    def set_state_from_observation(self, obs: NDArray[np.float64]) -> None:
        """Put the env in the state an observation describes (pelvis x, y = 0; solver warm start cleared).

        Stepping from there gives what stepping from the original state gave, up to the warm start of MuJoCo's
        constraint solver, which no observation carries and which the Menagerie model's single solver iteration
        makes visible at touch-downs (measured in docs/cassie.md, "On-board models").
        """
        qpos, qvel = decode_observation(np.asarray(obs, dtype=np.float64)[None])
        mujoco.mj_resetData(self.model, self.data)
        self.set_state(qpos[0], qvel[0])

    def _expert_action(self, obs: NDArray[np.float64]) -> NDArray[np.float64]:
        assert self._expert is not None
        action = np.asarray(self._expert(obs), dtype=np.float64).reshape(-1)
        if action.shape != (NUM_MOTORS,):
            raise ValueError(f"the expert returned an action of shape {action.shape}, expected ({NUM_MOTORS},)")
        return action

    def _unstable_count(self) -> int:
        return sum(int(self.data.warning[w].number) for w in _UNSTABLE)

    def step(  # type: ignore[override]  # MujocoEnv declares every info value a float; "unstable" is a bool
        self, action: NDArray[np.float32]
    ) -> tuple[NDArray[np.float64], float, bool, bool, dict[str, Any]]:
        model, data = self.model, self.data  # data may be swapped in by the simulator model: read it per call
        agent = np.clip(np.asarray(action, dtype=np.float64).reshape(NUM_MOTORS), -1.0, 1.0)
        offset = agent if self._expert is None else agent + self._expert_action(self._get_obs())
        data.ctrl[:] = np.clip(NOMINAL_POSE + ACTION_SCALE * offset, self._target_low, self._target_high)
        xy_before = data.qpos[0:2].copy()
        unstable_before = self._unstable_count()
        effort = np.zeros(NUM_MOTORS)
        force = data.actuator_force  # view, refreshed by every mj_step
        for _ in range(self.frame_skip):
            mujoco.mj_step(model, data)
            effort += np.square(force)
        # Kinematics, contacts and their forces of the final state for the reward (mj_step leaves them at the
        # state before its last integration); the solver's warm start is untouched, so the dynamics are too.
        mujoco.mj_forward(model, data)
        qpos = data.qpos
        qpos[PHASE_QPOS] = (qpos[PHASE_QPOS] + CONTROL_DT / GAIT_PERIOD) % 1.0
        last_action = qpos[LAST_ACTION_QPOS].copy()
        qpos[LAST_ACTION_QPOS] = agent

        velocity = (qpos[0:2] - xy_before) / self.dt  # (vx, vy) averaged over the step
        command = qpos[COMMAND_QPOS]
        speed = np.exp(-((velocity[0] - command) ** 2 + velocity[1] ** 2) / SPEED_SIGMA**2)
        qx, qy = qpos[4], qpos[5]  # quaternion of the pelvis; its z axis has world z component 1 - 2 (qx^2 + qy^2)
        tilt_sq = 4.0 * (qx**2 + qy**2) / float(np.sum(np.square(qpos[3:7])))  # 2 (1 - cos tilt) ~ tilt^2
        upright = np.exp(-tilt_sq / TILT_SIGMA**2)
        gait = self._gait_term(qpos[PHASE_QPOS])
        action_rate = float(np.mean(np.square(agent - last_action)))
        torque = float(np.mean(effort / self.frame_skip / TORQUE_LIMITS**2))
        terms = {
            "reward_speed": W_SPEED * float(speed),
            "reward_upright": W_UPRIGHT * float(upright),
            "reward_gait": W_GAIT * gait,
            "reward_action_rate": -W_ACTION_RATE * action_rate,
            "reward_torque": -W_TORQUE * torque,
        }
        reward = float(sum(terms.values()))

        obs = self._get_obs()
        unstable = self._unstable_count() > unstable_before
        terminated = bool(unstable or not np.isfinite(obs).all() or qpos[2] < MIN_PELVIS_HEIGHT)
        info = {
            **terms,
            "x_velocity": float(velocity[0]),
            "y_velocity": float(velocity[1]),
            "command": float(command),
            "phase": float(qpos[PHASE_QPOS]),
            "pelvis_height": float(qpos[2]),
            "unstable": unstable,
        }
        if self.render_mode == "human":
            self.render()
        return obs, reward, terminated, False, info

    def _gait_term(self, phase: float) -> float:
        """Periodic gait term in [0, 1]: the stance foot should not move, the swing foot should carry no load."""
        model, data = self.model, self.data
        normal = [0.0, 0.0]
        wrench = np.zeros(6)
        for i in range(data.ncon):
            contact = data.contact[i]
            for foot, geoms in enumerate(self._foot_geoms):
                if contact.geom1 in geoms or contact.geom2 in geoms:
                    mujoco.mj_contactForce(model, data, i, wrench)
                    normal[foot] += abs(wrench[0])  # the first component is along the contact normal
        left_stance = 0.5 * (1.0 + np.tanh(np.sin(2.0 * np.pi * phase) / GAIT_BLEND))
        velocity = np.zeros(6)
        total = 0.0
        for foot, stance in enumerate((left_stance, 1.0 - left_stance)):
            mujoco.mj_objectVelocity(model, data, mujoco.mjtObj.mjOBJ_BODY, self._feet[foot], velocity, 0)
            still = np.exp(-float(np.sum(np.square(velocity[3:]))) / FOOT_SPEED_SIGMA**2)  # [3:] is linear velocity
            unloaded = np.exp(-((normal[foot] / self._weight) ** 2) / FOOT_FORCE_SIGMA**2)
            total += stance * still + (1.0 - stance) * unloaded
        return float(total / 2.0)


# ----------------------------------------------------------------------- on-board models: simulator, ensemble
def decode_observation(obs: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(M, OBS_DIM) observations -> qpos (M, NQ), qvel (M, NV) of :class:`CassieWalkEnv`'s model.

    Exact but for the pelvis x and y (set to 0: nothing depends on them) and the phase, rebuilt from its sine and
    cosine (to about 1e-16). The controller registers' velocities are 0, as the env keeps them.
    """
    rows = obs.shape[0]
    qpos = np.zeros((rows, NQ))  # (M, NQ)
    qvel = np.zeros((rows, NV))  # (M, NV)
    qpos[:, 2:7] = obs[:, OBS_HEIGHT_QUAT]
    qpos[:, 7:ROBOT_NQ] = obs[:, OBS_JOINT_POS]
    qpos[:, PHASE_QPOS] = np.mod(np.arctan2(obs[:, OBS_CLOCK.start], obs[:, OBS_CLOCK.start + 1]) / (2.0 * np.pi), 1.0)
    qpos[:, COMMAND_QPOS] = obs[:, OBS_COMMAND]
    qpos[:, LAST_ACTION_QPOS] = obs[:, OBS_LAST_ACTION]
    qvel[:, 0:6] = obs[:, OBS_PELVIS_VEL]
    qvel[:, 6:ROBOT_NV] = obs[:, OBS_JOINT_VEL]
    return qpos, qvel


def cassie_walk_termination(obs: th.Tensor, actions: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
    """CassieWalk-v0's ``terminated`` for learned-model rollouts: pelvis height below the limit or a non-finite obs."""
    return ~th.isfinite(next_obs).all(dim=1) | (next_obs[:, 0] < MIN_PELVIS_HEIGHT)


register_decoder(CASSIE_ENV_ID, decode_observation, OBS_DIM, neutral_kwargs=("command_range",))
register_termination_fn(CASSIE_ENV_ID, cassie_walk_termination)
