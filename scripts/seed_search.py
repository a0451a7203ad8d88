"""Enqueue known points into the detour_search study before its first trial (issue #15).

    python scripts/seed_search.py                 # multirun/detour_search/study.db
    acslwl-run -m +sweep=detour_search            # its first trials are the enqueued points

The Optuna sweeper asks the study for trials; a study created here with enqueued trials
(``study.enqueue_trial``) hands those out first, then its TPE sampler takes over with every result
(enqueued ones included) as history. The points (all inside the declared search space):

* ``paper``: the SPEC defaults (the paper's prior and utility, per-step test at alpha = 0.05);
* ``sidestep``: the same with ``agent.p = 0.65`` (SPEC §8: from p = 0.65 the agent climbs back);
* ``cheap_aside``: p = 0.65 with ``agent.c_aside = 0.99`` (a side step does not raise the predicted
  touch probability) and ``utility.energy_scale = 0.02`` (side steps nearly free);
* ``calibrated``: the SPEC defaults with ``surprise.calibration = model_world``;
* ``grouped_heading``: p = 0.65 with ``utility.heading = utility.depth = -2`` and
  ``agent.d_up = 0.1``: a one-bin heading change near the target then has the utility of a one-bin
  depth increase, an outcome the prior thinks possible (d_up > 0), so the HA changes that the prior
  calls impossible (SF = 0, SA = 5) no longer have a utility of prior probability 0;
* ``grouped_heading_cheap``: the same with ``agent.c_aside = 0.99`` and ``utility.energy_scale = 0.02``;
* ``grouped_strict``, ``grouped_calibrated``, ``grouped_paper_strict``: ``grouped_heading`` with
  ``surprise.detect_threshold = 0.999`` (|C_U| >= 3.09), with ``surprise.calibration = model_world``,
  and the former at the paper's p = 0.2 (the grouped HA changes have |C_U| of about 2.1, above the
  SPEC threshold 1.96 and below these).

The ``grouped_*`` points were added (``--add``) while the search ran, after its first trials and the pilot
showed that the no-fence detections are HA changes of prior probability 0 (docs/operating-region.md).
"""

from __future__ import annotations

import argparse
import pathlib

ROOT = pathlib.Path(__file__).resolve().parents[1]
STUDY = ROOT / "multirun" / "detour_search"

PAPER = {
    "agent.p": 0.2, "agent.l_left": 0.5, "agent.l_straight": 0.6, "agent.l_right": 0.65,
    "agent.c_straight": 0.99, "agent.c_aside": 0.95, "agent.d_up": 0.0,
    "utility.depth": -2.0, "utility.heading": -1.0, "utility.tvf": 10.0, "utility.bump": -10.0,
    "utility.energy_scale": 0.1,
    "surprise.test": "per_step", "surprise.alpha": 0.05, "surprise.detect_threshold": 0.975,
    "surprise.calibration": "none", "em.data": "cumulative", "em.kappa": 1.0,
}
POINTS = {
    "paper": PAPER,
    "sidestep": {**PAPER, "agent.p": 0.65},
    "cheap_aside": {**PAPER, "agent.p": 0.65, "agent.c_aside": 0.99, "utility.energy_scale": 0.02},
    "calibrated": {**PAPER, "surprise.calibration": "model_world"},
    "grouped_heading": {**PAPER, "agent.p": 0.65, "utility.heading": -2.0, "agent.d_up": 0.1},
    "grouped_heading_cheap": {**PAPER, "agent.p": 0.65, "utility.heading": -2.0, "agent.d_up": 0.1,
                              "agent.c_aside": 0.99, "utility.energy_scale": 0.02},
}
POINTS["grouped_strict"] = {**POINTS["grouped_heading"], "surprise.detect_threshold": 0.999}
POINTS["grouped_calibrated"] = {**POINTS["grouped_heading"], "surprise.calibration": "model_world"}
POINTS["grouped_paper_strict"] = {**POINTS["grouped_strict"], "agent.p": 0.2}
INITIAL = ("paper", "sidestep", "cheap_aside", "calibrated")


def main(argv: list[str] | None = None) -> int:
    import optuna

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--study-dir", type=pathlib.Path, default=STUDY)
    parser.add_argument("--points", default=",".join(INITIAL), help="comma-separated names of POINTS")
    parser.add_argument("--add", action="store_true", help="enqueue into a study that already has trials")
    args = parser.parse_args(argv)
    args.study_dir.mkdir(parents=True, exist_ok=True)
    storage = f"sqlite:///{args.study_dir / 'study.db'}"
    study = optuna.create_study(study_name="detour_search", storage=storage, direction="maximize",
                                load_if_exists=True)
    if study.trials and not args.add:
        print(f"seed_search: the study already has {len(study.trials)} trials; nothing enqueued")
        return 0
    for name in args.points.split(","):
        study.enqueue_trial(POINTS[name])
        print(f"seed_search: enqueued {name}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
