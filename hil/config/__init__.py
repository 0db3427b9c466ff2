"""Run configuration: the run file and every choice type it names."""
