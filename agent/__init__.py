"""auvswarm.agent: the AUV; its modules, the pure core and the shell: docs/architecture.md, "Layers"."""
