"""Benchmark of the report on a synthetic study of the quick protocol's size (per subject ~30
epochs: 3+3 pre-training, 15 training + 3 testing, 3+3 post-training; 300 samples per episode).

    python -m bench.report            # 20 subjects; target: build_report < 30 s
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import pandas as pd

from tahsc.analysis.report import build_report
from tahsc.analysis.synthetic import SyntheticDesign, synthetic_study

TARGET_S = 30.0


def bench_report(
    n_subjects: int = 20, *, out_dir: str | Path | None = None, samples_per_episode: int = 300, seed: int = 0
) -> dict[str, object]:
    """Time `build_report` on a synthetic study of `n_subjects`.

    Returns ``n_subjects, n_episodes, n_epochs, n_samples, n_stats_rows, generate_s,
    build_report_s, target_s, within_target`` and ``out_dir``.
    """
    design = SyntheticDesign(n_subjects=n_subjects, samples_per_episode=samples_per_episode, seed=seed)
    t0 = time.perf_counter()
    episodes, samples, questionnaires = synthetic_study(design)
    generate_s = time.perf_counter() - t0
    policies = pd.DataFrame(
        {
            "policy_id": ["P-zero", *(f"P-S{i:02d}" for i in range(n_subjects))],
            "subject": ["S00", *(f"S{i:02d}" for i in range(n_subjects))],
            "sha256": [f"{i:064x}" for i in range(n_subjects + 1)],
        }
    )
    with tempfile.TemporaryDirectory() as tmp:
        target = Path(out_dir) if out_dir else Path(tmp)
        t0 = time.perf_counter()
        paths = build_report(episodes, samples, target, questionnaires=questionnaires, policies=policies)
        build_s = time.perf_counter() - t0
        n_rows = sum(1 for _ in open(paths["stats"], encoding="utf-8")) - 1
    return {
        "n_subjects": n_subjects,
        "n_episodes": len(episodes),
        "n_epochs": int(episodes.groupby(["subject", "stage", "block", "epoch", "phase"]).ngroups),
        "n_samples": len(samples),
        "n_stats_rows": n_rows,
        "generate_s": round(generate_s, 2),
        "build_report_s": round(build_s, 2),
        "target_s": TARGET_S,
        "within_target": build_s < TARGET_S,
        "out_dir": str(out_dir) if out_dir else None,
    }


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m bench.report", description=__doc__.splitlines()[0])
    parser.add_argument("--subjects", type=int, default=20)
    parser.add_argument("--out", default=None, help="keep the report here")
    args = parser.parse_args(argv)
    print(json.dumps(bench_report(args.subjects, out_dir=args.out), indent=2))


if __name__ == "__main__":
    main()
