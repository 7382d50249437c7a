"""Runtime: the launcher, worker processes and the lockstep loop that steps the stages."""
