"""The real-time side: the loop, its drive seams, scheduling, stats, runner, live control."""
