"""`tahsc sim check`: what a stored policy does on the simulator, without training: its testing-epoch
time against the same simulated user unassisted, and whether it pushes the way the user goes in
each direction (`controller.evaluation.push_along_path`).

The scenes are fresh (a simulator seed the training did not use, by default), so the check says how
the policy generalises, not how it did on the episodes it learned from."""

from __future__ import annotations

import zipfile
from dataclasses import replace
from pathlib import Path


CHECK_SEED = 1000
"""Default simulator seed of the check: the reproduction's seeds are 0 up to the number of seeds,
so its scenes are new to the policy."""


def _is_export(path: Path) -> bool:
    """A store's policy export (a zip of policy.pt and metadata.json), not a policy file (which
    torch also writes as a zip)."""
    if not zipfile.is_zipfile(path):
        return False
    with zipfile.ZipFile(path) as zf:
        return "metadata.json" in zf.namelist()


def sim_check(policy: str | Path, *, episodes: int = 10, epochs: int = 5, seed: int = CHECK_SEED,
              demos: str | None = None, user_model: str = "effort") -> dict:
    """Check a policy file on the simulator: `epochs` unassisted and `epochs` assisted testing
    epochs (no noise, no learning), then `episodes` noise-free episodes per direction for the push
    along the path. Returns the figures (JSON-ready)."""
    path = Path(policy)
    if episodes < 1 or epochs < 1:
        raise ValueError("--episodes and --epochs must be at least 1")
    if user_model not in ("effort", "paper"):
        raise ValueError(f"--user-model must be effort or paper, not {user_model!r}")
    if not path.is_file():
        raise FileNotFoundError(f"policy file {path} does not exist")
    if demos is not None and not Path(demos).exists():
        raise FileNotFoundError(f"demo dataset {demos} does not exist")
    import torch

    from tahsc.controller.episode import EpisodeConfig
    from tahsc.controller.evaluation import check_policy
    from tahsc.controller.policy_file import PolicyFileError, load_policy
    from tahsc.controller.reproduction import SimSetup, make_sim_rig
    from tahsc.controller.task_detector import detector_seed_for_policy

    torch.set_num_threads(1)
    if _is_export(path):  # a study's policy, exported from the app or the store
        from tahsc.subjects import read_policy_export

        data, _ = read_policy_export(path)  # its sha256 checked against the export's metadata
        try:
            loaded = load_policy(data)
        except PolicyFileError as e:
            raise PolicyFileError(f"{path} (policy.pt): {e}") from e
    else:
        loaded = load_policy(path)  # refuses a tampered or pickled file, naming it and the problem
    meta = loaded.metadata
    arch = meta.get("architecture", {})
    camera = (arch.get("task_source") or ("camera" if arch.get("feature_dim") else "given")) == "camera"
    if "x_mm_s" not in meta:
        raise ValueError(f"{path}: no x_mm_s in its metadata (the reward's speed threshold); not a TAHSC policy file")
    ep = replace(EpisodeConfig(), x_mm_s=float(meta["x_mm_s"]),
                 omega_mm=float(meta.get("omega_mm", EpisodeConfig().omega_mm)),
                 f_max_n=float(meta.get("f_max_n", EpisodeConfig().f_max_n)))
    detector_seed = detector_seed_for_policy(meta, str(path)) if camera else None
    rig = make_sim_rig(SimSetup(demos_path=demos, camera=camera,
                                sim_overrides={} if user_model == "effort" else {"effort_gain": 0.0}), seed)
    task = None
    if camera:
        import warnings

        from tahsc.controller.task_detector import RandomFeaturesWarning
        from tahsc.controller.training import CameraTask

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RandomFeaturesWarning)  # the metadata says which weights
            task = CameraTask(rig, None, detector_seed)
    figures = check_policy(rig, loaded.snapshot(), ep, task=task, epochs=epochs, episodes_per_direction=episodes)
    return {
        "policy": str(path),
        "weights_sha256": meta.get("weights_sha256"),
        "task_source": "camera" if camera else "given",
        "simulator_seed": seed,
        "user_model": user_model,
        "x_mm_s": float(meta["x_mm_s"]),
        **figures,
        **({"task_frames": task.episodes, "detector_seed": detector_seed} if camera else {}),
    }


def describe(figures: dict) -> str:
    """The check in a few lines for the terminal."""
    f, push = figures, figures["push_along_path_n"]
    lines = [
        f"{f['policy']} ({f['task_source']} task source), simulator seed {f['simulator_seed']}, "
        f"{f['user_model']} user model",
        f"epoch time: {f['assisted_epoch_time_s']:.2f} s assisted against {f['unassisted_epoch_time_s']:.2f} s "
        f"unassisted ({100 * f['reduction_vs_unassisted']:.1f}% below; {f['epochs']} epochs each; "
        f"{f['assisted_timeouts']} assisted episodes at the time limit)",
        "push along the path (N, mean +- standard error; > 0 = the way the task goes):",
    ]
    for d in ("+1", "-1"):
        se = "n/a" if push["se"][d] is None else f"{push['se'][d]:.2f}"
        lines.append(f"  direction {d}: {push[d]:+.2f} +- {se} "
                     f"({push['episodes_positive'][d]:.0%} of {push['episodes']} episodes > 0)")
    return "\n".join(lines)
