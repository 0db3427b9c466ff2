"""Pure control-design math (numpy/scipy only)."""
