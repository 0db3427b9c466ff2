"""From a run configuration to the objects of a run: law, plant, reference."""
