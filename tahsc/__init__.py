"""TAHSC Lab: deep-RL haptic shared control as a human-subject study platform.

The distribution installs one import name, ``tahsc``. Its sub-packages are the repository's
top-level folders, mapped by setuptools' package-dir (pyproject.toml), so nothing generic lands
in site-packages:

    tahsc.controller  controller/  the paper's controller: teleoperation, DDPG, AR-p, reward, task detector
    tahsc.rig         rig/         the simulator, simulated subjects, Touch, Dobot, webcam, real-time loop
    tahsc.subjects    subjects/    the study store (SQLite or PostgreSQL via SQLAlchemy)
    tahsc.protocol    protocol/    the four-stage study engine, crash-safe
    tahsc.analysis    analysis/    metrics, tests, figures, reports (tidy tables in and out)
    tahsc.simstudy    simstudy/    the paper's simulation study: Algorithm 1 with baselines, the reproduction, sim check
    tahsc.study       study/       the faces: the Streamlit app and the `tahsc` command line

This folder itself holds the bottom layer every package may import and that imports none of
them: `tahsc.vocabulary` (the words the packages share) and `tahsc.files` (atomic writes,
checksums, the code version).
"""
