"""The reference y_m: its trajectories and the one dispatch by kind."""
