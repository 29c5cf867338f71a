"""One episode of the TAHSC controller driving a rig: the control loop that ties the master side,
the slave side, the teleoperation controller and the RL-controller together.

It lives in `controller/` because it needs the controller (teleoperation, reward, policy) and only
the rig's interface; `rig/` stays ignorant of the controller. The loop is the same for the simulator
and the real rig: the rig's clock decides whether a tick advances simulated physics or sleeps until
the next real-time deadline.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from tahsc.controller.noise import ARProcess
from tahsc.controller.reward import assistive_reward, terminal_reward
from tahsc.controller.teleop import TeleopConfig, manipulator_velocity
from tahsc.rig.interface import Rig, RigFault, effective_force_limit, safe_force
from tahsc.vocabulary import OUTCOMES, SAMPLE_VALUE_COLUMNS, Outcome, Samples

Policy = Callable[[np.ndarray], np.ndarray]
"""Maps one observation to an action in the unit ball (force / f_max)."""

TaskFn = Callable[[dict[str, Any]], np.ndarray]
"""A task source: called once at an episode's start with the rig's setup info, returns the task
code (e.g. the camera features of the episode's first frame)."""


@dataclass(frozen=True)
class EpisodeConfig:
    """What one episode needs besides the rig and the policy."""

    omega_mm: float = 320.0
    """State scale omega (eq. 6): the largest coordinate either device reaches (the Dobot's
    320 mm reach), so scaled positions land in [-1, 1]."""
    f_max_n: float = 1.0
    """Largest assistive force magnitude the controller outputs (c in the reward). On a device
    whose continuous force limit is lower, the episode uses that limit instead
    (`rig.interface.effective_force_limit`, recorded as info["f_max_effective_n"])."""
    x_mm_s: float = 150.0
    """Reward speed threshold x: the largest user speed under random forces (calibrated)."""
    time_limit_s: float = 8.0
    """A stalled episode ends here and counts as unsuccessful."""
    sigma: float = 0.3
    """Scale of the AR-p exploration noise added to mu(s) (in action units, |a| <= 1)."""
    teleop: TeleopConfig = field(default_factory=TeleopConfig)


@dataclass
class EpisodeResult:
    """Everything one episode produced. Transitions have absorbing flag 0 until `label()`."""

    direction: int
    outcome: str
    """'successful' (manipulator reached the goal), 'unsuccessful' (time limit, or the operator
    said so), 'failed' (fault / e-stop / operator: discard and repeat)."""
    timeout: bool
    steps: int
    duration_s: float
    obs: np.ndarray
    act: np.ndarray
    rew: np.ndarray
    next_obs: np.ndarray
    absorbing: np.ndarray
    samples: np.ndarray
    """(steps, len(SAMPLE_VALUE_COLUMNS)) in `tahsc.vocabulary.SAMPLE_VALUE_COLUMNS` order (the store's
    samples table takes it as is); columns by name with `tahsc.vocabulary.Samples`."""
    info: dict[str, Any] = field(default_factory=dict)
    """The rig's setup info (arrays left out), its end-of-episode diagnostics, and why the episode
    stopped (stopped, fault, fault_on_stop) or which force limit it used (f_max_effective_n)."""
    labelled: bool = False

    @property
    def episode_return(self) -> float:
        """The sum of the episode's rewards."""
        return float(self.rew.sum())

    @property
    def mean_speed_mm_s(self) -> float:
        """The mean haptic tip speed |v_H| over the episode's samples."""
        if self.steps == 0:
            return 0.0
        return float(np.linalg.norm(self.samples[:, Samples.HAPTIC_VEL], axis=1).mean())

    @property
    def mean_force_n(self) -> float:
        """The mean assistive force magnitude |f_H| (as felt) over the episode's samples."""
        if self.steps == 0:
            return 0.0
        return float(np.linalg.norm(self.samples[:, Samples.FORCE], axis=1).mean())

    def label(self, outcome: str) -> EpisodeResult:
        """Apply the operator's (or the simulator's) verdict, Algorithm 1: successful -> last reward
        +10 and absorbing; unsuccessful -> -10 and absorbing; failed -> transitions are discarded
        (by the caller) and the episode repeated."""
        if self.labelled:
            raise RuntimeError("episode already labelled")
        if outcome not in OUTCOMES:
            raise ValueError(f"outcome must be successful, unsuccessful or failed, not {outcome!r}")
        self.outcome = outcome
        self.labelled = True
        if outcome != Outcome.FAILED and self.steps > 0:
            self.rew[-1] += terminal_reward(outcome == Outcome.SUCCESSFUL)
            self.absorbing[-1] = 1.0
            self.samples[-1, Samples.REWARD] = self.rew[-1]
        return self


def observation(p_m_mm: np.ndarray, p_h_mm: np.ndarray, task: np.ndarray, omega_mm: float) -> np.ndarray:
    """s = [p_M / omega, p_H / omega, task] (eqs. 5-7)."""
    return np.concatenate([p_m_mm / omega_mm, p_h_mm / omega_mm, task])


def limit_action(a: np.ndarray) -> np.ndarray:
    """Force limiting in action units: the unit ball; non-finite in, zero out."""
    return safe_force(a, 1.0)


StopTest = Callable[[], bool | str | None]
"""A stop test polled every step: falsy to go on, or the reason to stop (a string such as
"pause" or "e-stop", recorded as `info["stopped"]`; True is recorded as "operator")."""


def run_episode(
    rig: Rig,
    direction: int,
    policy: Policy | None,
    config: EpisodeConfig,
    *,
    task: np.ndarray | TaskFn | None = None,
    noise: ARProcess | None = None,
    should_stop: StopTest | None = None,
    on_step: Callable[[int, np.ndarray], None] | None = None,
    begin_kwargs: dict[str, Any] | None = None,
) -> EpisodeResult:
    """Run one episode until the manipulator reaches the goal, the time limit, or a fault.

    policy: None = no assistance (zero force). noise: AR-p exploration (training episodes).
    task: the task code appended to the state (default: [direction], the simulator's given task),
    or a function of the episode's setup info returning it (the camera task detector).
    should_stop: polled every step (pause / abort / e-stop from the app) -> 'failed'. It returns a
    falsy value to go on, or a reason: a string (e.g. "pause", "e-stop") recorded as
    `info["stopped"]`, or True, recorded as "operator".
    on_step: called with (step, sample row) for live views.
    The returned result is not labelled yet: the sim labels it from `outcome`, the operator may
    override it.

    Force. The action a is mapped to the force a * f, f = min(config.f_max_n, the master's
    continuous limit) (`effective_force_limit`); the reward and the samples' force columns are the
    force the device reports it rendered (`MasterReading.force_n`, what the subject felt), or the
    commanded one when it reports none (the simulator, whose rendered force is the commanded one
    within f_max).
    """
    max_steps = int(round(config.time_limit_s / rig.clock.period_s))
    n_obs_hint = 7
    obs_l: list[np.ndarray] = []
    act_l: list[np.ndarray] = []
    rew_l: list[float] = []
    nobs_l: list[np.ndarray] = []
    samp_l: list[np.ndarray] = []
    tel = config.teleop
    outcome: str = Outcome.UNSUCCESSFUL.value
    timeout = False
    info: dict[str, Any] = {}
    f_max = effective_force_limit(config.f_max_n, rig.master.limits)
    if f_max != config.f_max_n:
        info["f_max_effective_n"] = f_max
    try:
        setup = rig.begin_episode(direction, **(begin_kwargs or {}))
        if callable(task):
            task_code = np.asarray(task(setup.info), dtype=np.float64)
        else:
            task_code = np.array([float(direction)]) if task is None else np.asarray(task, dtype=np.float64)
        info.update({k: v for k, v in setup.info.items() if not isinstance(v, np.ndarray)})
        if noise is not None:
            noise.reset()
        m, s = rig.master.read(), rig.slave.read()
        obs = observation(s.position_mm, m.position_mm, task_code, config.omega_mm)
        n_obs_hint = len(obs)
        t0 = m.time_s
        goal, tol = setup.goal_slave_mm, setup.goal_tolerance_mm
        for step in range(max_steps):
            stop = should_stop() if should_stop is not None else None
            if stop:
                outcome = Outcome.FAILED.value
                info["stopped"] = stop if isinstance(stop, str) else "operator"
                break
            a = policy(obs) if policy is not None else np.zeros(3)
            if noise is not None:
                a = a + config.sigma * noise.sample()
            a = limit_action(a)
            force = a * f_max
            rig.master.command_force(force)
            rig.slave.command_velocity(
                manipulator_velocity(m.position_mm, s.position_mm, xi=tel.xi, offset=tel.offset_mm, k_m=tel.k_m)
            )
            rig.clock.tick()
            m, s = rig.master.read(), rig.slave.read()
            if not (
                np.all(np.isfinite(m.position_mm))
                and np.all(np.isfinite(m.velocity_mm_s))
                and np.all(np.isfinite(s.position_mm))
            ):
                raise RigFault("non-finite position or velocity read from the rig")
            felt = force if m.force_n is None else np.asarray(m.force_n, dtype=np.float64)
            r = assistive_reward(felt, m.velocity_mm_s, x=config.x_mm_s, f_max=f_max)
            next_obs = observation(s.position_mm, m.position_mm, task_code, config.omega_mm)
            obs_l.append(obs)
            act_l.append(a)
            rew_l.append(r)
            nobs_l.append(next_obs)
            row = np.concatenate([[m.time_s - t0], m.position_mm, m.velocity_mm_s, felt, s.position_mm, [r]])
            samp_l.append(row)
            if on_step is not None:
                on_step(step, row)
            obs = next_obs
            if float(np.linalg.norm(s.position_mm - goal)) < tol:
                outcome = Outcome.SUCCESSFUL.value
                break
        else:
            outcome, timeout = Outcome.UNSUCCESSFUL.value, True
    except RigFault as e:
        outcome = Outcome.FAILED.value
        info["fault"] = str(e)
    finally:
        try:
            rig.master.zero_force()
            rig.slave.stop()
            info.update(rig.end_episode() or {})
        except RigFault as e:  # the session survives a device that fails while stopping
            outcome = Outcome.FAILED.value
            info["fault_on_stop"] = str(e)
    n = len(rew_l)
    d = n_obs_hint
    return EpisodeResult(
        direction=direction,
        outcome=outcome,
        timeout=timeout,
        steps=n,
        # measured time of the last sample: on a real-time rig overruns stretch an episode beyond
        # steps x period (in simulation both are the same)
        duration_s=round(float(samp_l[-1][0]), 6) if n else 0.0,
        obs=np.array(obs_l).reshape(n, d),
        act=np.array(act_l).reshape(n, 3),
        rew=np.array(rew_l, dtype=np.float64),
        next_obs=np.array(nobs_l).reshape(n, d),
        absorbing=np.zeros(n),
        samples=np.array(samp_l).reshape(n, len(SAMPLE_VALUE_COLUMNS)),
        info=info,
    )
