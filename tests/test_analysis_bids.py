"""The BIDS-style export: names, sidecars with units and sampling rate, no-header motion files."""

from __future__ import annotations

import json

import pandas as pd
import pytest

from tahsc.analysis.bids import bids_label, write_bids

try:
    from test_analysis_synth import make_study
except ImportError:  # pragma: no cover
    from tests.test_analysis_synth import make_study


@pytest.fixture(scope="module")
def export(tmp_path_factory):
    episodes, samples = make_study(2, epochs_per_cell=2, training_epochs=5, n_samples=25)
    root = tmp_path_factory.mktemp("bids")
    policies = pd.DataFrame({"policy_id": ["P-zero"], "sha256": ["ab" * 32]})
    result = write_bids(episodes, samples, root, policies=policies, sampling_rate_hz=100)
    return episodes, samples, root, result


def test_top_level_files(export):
    episodes, _, root, _ = export
    description = json.loads((root / "dataset_description.json").read_text())
    assert description["BIDSVersion"] and description["DatasetType"] == "raw"
    participants = pd.read_csv(root / "participants.tsv", sep="\t")
    assert list(participants["participant_id"]) == ["sub-S00", "sub-S01"]
    assert "x_mm_s" in json.loads((root / "participants.json").read_text())
    assert json.loads((root / "participants.json").read_text())["x_mm_s"]["Units"] == "mm/s"


def test_motion_file_names_and_sidecars(export):
    episodes, samples, root, result = export
    episode_id = int(episodes[episodes["subject"] == "S01"]["episode_id"].iloc[0])
    stem = root / "sub-S01" / "motion" / f"sub-S01_task-pickplace_tracksys-haptic_run-{episode_id}"
    for suffix in ("_motion.tsv", "_motion.json", "_channels.tsv", "_channels.json"):
        assert stem.with_name(stem.name + suffix).exists(), suffix
    manip = stem.with_name(stem.name.replace("tracksys-haptic", "tracksys-manipulator") + "_motion.tsv")
    assert manip.exists()
    assert len(result["motion"]) == 2 * len(episodes)

    sidecar = json.loads(stem.with_name(stem.name + "_motion.json").read_text())
    assert sidecar["SamplingFrequency"] == 100
    assert sidecar["TaskName"] == "pickplace" and sidecar["TrackingSystemName"]
    assert sidecar["ChannelUnits"]["assist_force_x"] == "N"
    assert sidecar["ChannelUnits"]["stylus_vel_x"] == "mm/s"
    s = samples[samples["episode_id"] == episode_id]
    expected_rate = (len(s) - 1) / (s["time_s"].iloc[-1] - s["time_s"].iloc[0])
    assert sidecar["SamplingFrequencyEffective"] == pytest.approx(expected_rate)

    channels = pd.read_csv(stem.with_name(stem.name + "_channels.tsv"), sep="\t")
    assert list(channels.columns[:5]) == ["name", "component", "type", "tracked_point", "units"]
    units = dict(zip(channels["name"], channels["units"]))
    assert units["stylus_pos_x"] == "mm" and units["latency"] == "s"
    force = channels[channels["name"].str.startswith("assist_force")]
    assert (force["type"] == "MISC").all() and (force["units"] == "N").all()
    assert force["description"].str.contains("assistive force").all()
    assert sidecar["MISCChannelCount"] == int((channels["type"] == "MISC").sum())

    motion = pd.read_csv(stem.with_name(stem.name + "_motion.tsv"), sep="\t", header=None)
    assert motion.shape == (len(s), len(channels))  # no header row; one column per channel
    assert motion.iloc[:, 1].to_numpy() == pytest.approx(s["haptic_x_mm"].to_numpy(), rel=1e-5)


def test_scans_and_derivatives(export):
    episodes, _, root, _ = export
    scans = pd.read_csv(root / "sub-S00" / "sub-S00_scans.tsv", sep="\t")
    assert (
        scans["filename"]
        .str.match(
            r"motion/sub-S00_task-pickplace_tracksys-\w+_run-\d+"
            r"_motion\.tsv"
        )
        .all()
    )
    assert {"stage", "condition", "epoch", "outcome", "acq_time"} <= set(scans.columns)
    assert (scans["outcome"] == "failed").any()  # failed episodes are exported, flagged
    derivatives = root / "derivatives" / "tahsc"
    assert json.loads((derivatives / "dataset_description.json").read_text())["DatasetType"] == "derivative"
    epochs = pd.read_csv(derivatives / "epochs.tsv", sep="\t")
    assert "time_per_epoch_s" in epochs and "sparc" in epochs
    assert json.loads((derivatives / "epochs.json").read_text())["time_per_epoch_s"]["Units"] == "s"
    assert (derivatives / "policies.tsv").read_text().count("ab" * 32) == 1
    assert len(pd.read_csv(derivatives / "episodes.tsv", sep="\t")) == len(episodes)


def test_sessions_and_labels(tmp_path):
    episodes, samples = make_study(1, epochs_per_cell=1, training_epochs=0, n_samples=10, fail_every=0)
    second = episodes.assign(session=2, episode_id=episodes["episode_id"] + 1000)
    samples2 = samples.assign(episode_id=samples["episode_id"] + 1000)
    samples2.loc[samples2.index[0], "force_x_n"] = float("nan")  # a dropped reading
    write_bids(pd.concat([episodes, second]), pd.concat([samples, samples2]), tmp_path)
    first = int(second["episode_id"].iloc[0])
    motion = (
        tmp_path
        / "sub-S00"
        / "ses-2"
        / "motion"
        / f"sub-S00_ses-2_task-pickplace_tracksys-haptic_run-{first}_motion.tsv"
    )
    assert motion.read_text().splitlines()[0].split("\t")[7] == "n/a"
    assert (tmp_path / "sub-S00" / "ses-2" / "motion").is_dir()
    assert list((tmp_path / "sub-S00" / "ses-1" / "motion").glob("sub-S00_ses-1_task-*_motion.tsv"))
    assert bids_label("S-01") == "S01"
    with pytest.raises(ValueError, match="no letters or digits"):
        bids_label("--")
