"""auvswarm.world: the truth (``truth``), the Zenoh engines (``engines``) and what users run
around them (``tools``); docs/architecture.md "Layers"."""
