"""The fleet: one robot's node (:mod:`.node`), its process (:mod:`.process`), the runner behind
``mrslam run`` (:mod:`.launcher`) and its deterministic replay order (:mod:`.scheduler`)."""

from mrslam.fleet.launcher import Fleet, RunOptions, choose_parts, run_fleet

__all__ = ["Fleet", "RunOptions", "choose_parts", "run_fleet"]
