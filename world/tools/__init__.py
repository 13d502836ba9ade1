"""What users run around the truth: the CLI, Table 2, the figures, the viewer and the sweeps."""
