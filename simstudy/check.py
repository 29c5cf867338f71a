"""`tahsc sim check`'s work: a stored policy (a policy file, or a study's policy export) on the
simulator, without training: `check_policy`'s figures and what the policy is (docs/simulation.md)."""

from __future__ import annotations

import warnings
import zipfile
from dataclasses import replace
from pathlib import Path
from typing import Any

import torch

from tahsc.controller.camera_task import CameraTask
from tahsc.controller.episode import EpisodeConfig
from tahsc.controller.policy_file import PolicyFileError, load_policy, policy_task_source
from tahsc.controller.task_detector import RandomFeaturesWarning, detector_seed_for_policy
from tahsc.simstudy.evaluation import check_policy
from tahsc.simstudy.reproduction import SimSetup, make_sim_rig
from tahsc.subjects import read_policy_export
from tahsc.vocabulary import TaskSource


def _is_export(path: Path) -> bool:
    """A store's policy export (a zip of policy.pt and metadata.json), not a policy file (which
    torch also writes as a zip)."""
    if not zipfile.is_zipfile(path):
        return False
    with zipfile.ZipFile(path) as zf:
        return "metadata.json" in zf.namelist()


def check_policy_file(
    path: Path, *, episodes: int, epochs: int, seed: int, demos: str | None, user_model: str
) -> dict[str, Any]:
    """Check the policy at `path` on the simulator of `seed` (arguments checked by the caller,
    `tahsc.study.sim_check.sim_check`). Returns the figures (JSON-ready)."""
    torch.set_num_threads(1)
    if _is_export(path):  # a study's policy, exported from the app or the store
        data, _ = read_policy_export(path)  # its sha256 checked against the export's metadata
        try:
            loaded = load_policy(data)
        except PolicyFileError as e:
            raise PolicyFileError(f"{path} (policy.pt): {e}") from e
    else:
        loaded = load_policy(path)  # refuses a tampered or pickled file, naming it and the problem
    meta = loaded.metadata
    camera = policy_task_source(meta) == TaskSource.CAMERA
    if "x_mm_s" not in meta:
        raise ValueError(f"{path}: no x_mm_s in its metadata (the reward's speed threshold); not a TAHSC policy file")
    ep = replace(
        EpisodeConfig(),
        x_mm_s=float(meta["x_mm_s"]),
        omega_mm=float(meta.get("omega_mm", EpisodeConfig().omega_mm)),
        f_max_n=float(meta.get("f_max_n", EpisodeConfig().f_max_n)),
    )
    detector_seed = detector_seed_for_policy(meta, str(path)) if camera else None
    rig = make_sim_rig(
        SimSetup(demos_path=demos, camera=camera, sim_overrides={} if user_model == "effort" else {"effort_gain": 0.0}),
        seed,
    )
    task: CameraTask | None = None
    if detector_seed is not None:  # a camera policy
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RandomFeaturesWarning)  # the metadata says which weights
            task = CameraTask(rig, None, detector_seed)
    figures = check_policy(rig, loaded.snapshot(), ep, task=task, epochs=epochs, episodes_per_direction=episodes)
    return {
        "policy": str(path),
        "weights_sha256": meta.get("weights_sha256"),
        "task_source": (TaskSource.CAMERA if camera else TaskSource.GIVEN).value,
        "simulator_seed": seed,
        "user_model": user_model,
        "x_mm_s": float(meta["x_mm_s"]),
        **figures,
        **({"task_frames": task.episodes, "detector_seed": detector_seed} if task is not None else {}),
    }


__all__ = ["check_policy_file"]
