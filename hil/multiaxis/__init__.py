"""Several axes on one bus (issue 19): docs/multi_axis.md."""
