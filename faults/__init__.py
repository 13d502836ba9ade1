"""auvswarm.faults: the imperfect sea and the imperfect processes, pure seeded models whose parameters
are checked with ``bus.declare``; its modules: docs/architecture.md, "Layers"."""
