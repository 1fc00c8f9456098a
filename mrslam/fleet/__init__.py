"""The fleet: one robot's node (:mod:`.node`), its process (:mod:`.process`), the runner behind
``mrslam run`` (:mod:`.launcher`) and its deterministic replay order (:mod:`.scheduler`)."""

import importlib


def __getattr__(name: str):  # the runner's names on first use: `mrslam robot` (standalone) does not load the runner
    if name in __all__:
        value = getattr(importlib.import_module("mrslam.fleet.launcher"), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = ["Fleet", "RunOptions", "choose_parts", "run_fleet"]
