"""Evaluation: matches and relative recall (:mod:`.matches`), a run's report computed without writing
(:mod:`.report`), ``mrslam eval`` (:mod:`.run_eval`) and the paper's evaluation protocol (:mod:`.protocol`)."""
