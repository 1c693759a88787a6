"""Real scenes in, trajectories out: point-cloud files, the trajectory file format and `ttviz transfer`."""
