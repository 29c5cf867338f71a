"""Algorithm 1's schedule, in one place: an epoch is one episode per direction; a training epoch
runs with AR-p exploration and |T| minibatch updates after each episode (`RLController.learn`);
a testing epoch (no noise, no learning) follows every `test_every`-th training epoch; a failed
episode is discarded and repeated. Both the simulation study (`tahsc.simstudy.training.train_run`)
and the study engine (its plan's slots, `tahsc.protocol.plan.plan_slots`) follow it
(docs/simulation.md, docs/protocol.md)."""

from __future__ import annotations

from collections.abc import Callable
from enum import StrEnum

from tahsc.controller.episode import EpisodeConfig, EpisodeResult, Policy, TaskFn, run_episode
from tahsc.controller.training import RLController
from tahsc.rig.interface import Rig
from tahsc.vocabulary import Outcome

DIRECTIONS: tuple[int, int] = (1, -1)
"""The directions of an epoch's episodes, in order (episode 0: +1, episode 1: -1)."""


class Phase(StrEnum):
    """An epoch's phase: `train` (exploration noise, learning) or `test` (neither)."""

    TRAIN = "train"
    TEST = "test"


def epoch_phases(epoch: int, *, train: bool, test_every: int) -> tuple[Phase, ...]:
    """What epoch `epoch` (from 1) of a block runs: a block that trains runs a training epoch,
    followed by a testing epoch when `test_every` divides `epoch` (0: never); a block that does
    not train runs a testing epoch."""
    if not train:
        return (Phase.TEST,)
    if test_every and epoch % test_every == 0:
        return (Phase.TRAIN, Phase.TEST)
    return (Phase.TRAIN,)


def schedule(epochs: int, test_every: int, *, train: bool = True) -> list[tuple[int, Phase]]:
    """Every (epoch, phase) of a block of `epochs` epochs, in run order."""
    return [
        (epoch, phase)
        for epoch in range(1, epochs + 1)
        for phase in epoch_phases(epoch, train=train, test_every=test_every)
    ]


def auto_label(result: EpisodeResult) -> EpisodeResult:
    """The simulator's labeller: reached the goal -> successful; time limit -> unsuccessful;
    a fault -> failed."""
    return result.label(result.outcome)


def run_epoch(
    rig: Rig,
    ctrl: RLController | None,
    episode_config: EpisodeConfig,
    *,
    train: bool,
    labeller: Callable[[EpisodeResult], EpisodeResult] = auto_label,
    max_repeats: int = 20,
    on_episode: Callable[[EpisodeResult], None] | None = None,
    task: TaskFn | None = None,
) -> list[EpisodeResult]:
    """One epoch: an episode in each direction. Failed episodes are discarded and repeated; in a
    training epoch each kept episode is learnt from before the next one runs."""
    out = []
    for direction in DIRECTIONS:
        for _ in range(max_repeats):
            policy: Policy | None = ctrl.policy if ctrl is not None else None
            noise = ctrl.noise if (train and ctrl is not None) else None
            r = labeller(run_episode(rig, direction, policy, episode_config, noise=noise, task=task))
            if on_episode is not None:
                on_episode(r)
            if r.outcome == Outcome.FAILED:
                continue
            if train and ctrl is not None:
                ctrl.learn(r)
            out.append(r)
            break
        else:
            raise RuntimeError(f"{max_repeats} consecutive failed episodes in direction {direction:+d}: check the rig")
    return out


__all__ = ["DIRECTIONS", "Phase", "auto_label", "epoch_phases", "run_epoch", "schedule"]
